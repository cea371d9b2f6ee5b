#!/usr/bin/env bash
# Creates .venv with the exact dev/CI environment (pins: requirements/dev.txt) and installs ltdata
# into it (editable). Safe to re-run. Needs Python 3.11; installs FFmpeg's shared libraries (for torchcodec) with apt when missing.
# `--tests` also makes what only the test suite needs: Debian's chromium (browser tests) and a Python 3.12
# venv with the newest stock LeRobot (.venv-lerobot-newest, pins: requirements/lerobot-newest.txt).
set -euo pipefail
cd "$(dirname "$0")/.."

WITH_TESTS=0
for arg in "$@"; do
  case "$arg" in
    --tests) WITH_TESTS=1 ;;
    *) echo "usage: $0 [--tests]" >&2; exit 2 ;;
  esac
done

PY="${PYTHON:-}"
if [ -z "$PY" ]; then
  if command -v python3.11 >/dev/null 2>&1; then PY=python3.11; else PY=python3; fi
fi

# torchcodec (LeRobot's video decoder) loads FFmpeg's shared libraries at run time. Take whichever
# major version the distribution ships (Debian 12: libavcodec59 ..., Debian 13 / Ubuntu 24.04: 61/60 ...)
# instead of hard-coding one release's package names.
FFMPEG_STEMS="libavcodec libavformat libavutil libswscale libswresample libavdevice libavfilter"
ffmpeg_missing() {
  for stem in $FFMPEG_STEMS; do
    ldconfig -p 2>/dev/null | grep -q "${stem}\.so\." || return 0
  done
  return 1
}
if ffmpeg_missing && command -v apt-get >/dev/null 2>&1; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  PKGS=""
  for stem in $FFMPEG_STEMS; do
    PKGS="$PKGS $(apt-cache pkgnames "$stem" | grep -E "^${stem}[0-9]+$" | sort -V | tail -1)"
  done
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $PKGS >/dev/null
elif ffmpeg_missing; then
  echo "warning: FFmpeg shared libraries not found and no apt-get; install FFmpeg (libavcodec etc.) for torchcodec" >&2
fi

[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/pip install -q --upgrade pip
.venv/bin/pip install -q -r requirements/dev.txt  # lerobot 0.4.4 and all its requirements, in range
.venv/bin/pip install -q --no-deps -e .
.venv/bin/pip check  # every installed package's requirements met: a failure here fails the install (and CI)
echo "ltdata installed in .venv ($(.venv/bin/python --version))"

if [ "$WITH_TESTS" = 1 ]; then
  # Debian's chromium: the browser the tests of `ltdata annotate` / `ltdata view` drive with Playwright
  # (never `playwright install`, which downloads a browser build of its own).
  if command -v apt-get >/dev/null 2>&1 && [ ! -x /usr/bin/chromium ]; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq chromium >/dev/null
  fi
  PY312=""
  if python3.12 --version >/dev/null 2>&1; then PY312="$(command -v python3.12)"; fi
  [ -n "$PY312" ] || PY312="$(ls -d "$HOME"/.pyenv/versions/3.12*/bin/python3.12 2>/dev/null | sort -V | tail -1 || true)"
  if [ -n "$PY312" ]; then
    [ -x .venv-lerobot-newest/bin/python ] || "$PY312" -m venv .venv-lerobot-newest
    .venv-lerobot-newest/bin/pip install -q --upgrade pip
    .venv-lerobot-newest/bin/pip install -q -r requirements/lerobot-newest.txt
    .venv-lerobot-newest/bin/pip check
    echo "newest stock LeRobot in .venv-lerobot-newest ($(.venv-lerobot-newest/bin/python --version))"
  else
    echo "warning: no Python 3.12: the newest-LeRobot interop tests will be skipped" >&2
  fi
fi
