"""Local web apps (the robot console; later the annotation and dataset viewers): one loopback server
and one security rule for all of them (ltdata/web/security.py, ltdata/web/server.py)."""
