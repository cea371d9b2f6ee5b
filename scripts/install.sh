#!/usr/bin/env bash
# Creates .venv with the exact dev/CI environment (pins: requirements/dev.txt) and installs ltdata
# into it (editable). Safe to re-run. Needs Python 3.11 and, for torchcodec, FFmpeg 5.1 shared libs.
set -euo pipefail
cd "$(dirname "$0")/.."

PY="${PYTHON:-}"
if [ -z "$PY" ]; then
  if command -v python3.11 >/dev/null 2>&1; then PY=python3.11; else PY=python3; fi
fi

FFMPEG_LIBS="libavcodec59 libavformat59 libavutil57 libswscale6 libswresample4 libavdevice59 libavfilter8"
if command -v dpkg >/dev/null 2>&1 && ! dpkg -s $FFMPEG_LIBS >/dev/null 2>&1; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $FFMPEG_LIBS >/dev/null
fi

[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/pip install -q --upgrade pip
.venv/bin/pip install -q -r requirements/dev.txt
# lerobot 0.4.4 pins torch<2.11; its real needs are in requirements/dev.txt.
.venv/bin/pip install -q --no-deps lerobot==0.4.4
.venv/bin/pip install -q --no-deps -e .
echo "ltdata installed in .venv ($(.venv/bin/python --version))"
