"""Test and benchmark support that must stay independent of ltdata's own writers."""
