#!/usr/bin/env bash
# Create the project's virtual environment with a Python >= 3.11 on a fresh
# Debian/Ubuntu machine, installing python3-venv (as root) when it is missing.
# usage: tools/bootstrap.sh PYTHON VENV
set -euo pipefail
py=${1:-python3}
venv=${2:-.venv}
if ! command -v "$py" >/dev/null 2>&1; then
  echo "bootstrap: '$py' not found; install Python 3.11 or newer (apt-get install python3)" >&2
  exit 1
fi
if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
  echo "bootstrap: $("$py" --version 2>&1) is too old; knee_contact needs Python 3.11 or newer (make PYTHON=python3.12 ...)" >&2
  exit 1
fi
apt_install() {
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "bootstrap: installing $* with apt-get"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
  else
    echo "bootstrap: please install $* (e.g. sudo apt-get install $*)" >&2
    exit 1
  fi
}
if ! "$py" -c 'import venv, ensurepip' >/dev/null 2>&1; then
  ver=$("$py" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
  apt_install "python${ver}-venv"
fi
rm -rf "$venv"
"$py" -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip setuptools wheel
echo "bootstrap: created $venv with $("$venv/bin/python" --version)"
