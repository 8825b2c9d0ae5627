#!/usr/bin/env bash
# Installs what the test suite needs beyond a Rust toolchain (Debian/Ubuntu; apt parts need root).
# Every test that needs one of these skips with a message when it is missing, so a user's machine
# without root still runs the rest. Prints the environment to export (MOCAP_BPY_PYTHON, AHRS_PYTHON,
# MOCAP_REF_PYTHON, MOCAP_PY_PYTHON).
#
#   deploy/install-test-deps.sh [--env-file FILE]
#
# Python venvs go to $MOCAP_VENV_DIR (default /var/tmp/open-mocap-venvs), outside the clone, so a
# machine that keeps them reuses them.
set -euo pipefail
cd "$(dirname "$0")/.."

env_file=""
[ "${1:-}" = "--env-file" ] && env_file="$2"

apt_pkgs=(
  iproute2 nftables          # recorder: network namespaces with injected loss
  openssl                    # secure Zenoh profile: CA and node certificates
  gcc-avr avr-libc arduino-core-avr binutils-avr   # firmware build
  simavr libsimavr-dev libelf-dev pkg-config       # firmware in the loop
  g++ make                   # firmware host tests
  procps util-linux coreutils                      # launch tests: pgrep, setsid, setpriv, mount, timeout
  blender libegl-mesa0 libgl1-mesa-dri             # Blender 3.4 (Debian) for the exporter's 3.4 checks
  chromium chromium-driver   # mocap-studio's page in a real headless browser (WebGL via SwiftShader)
  python3 python3-venv       # the venvs below (Debian's python3 has no ensurepip without python3-venv)
)
missing=()
for p in "${apt_pkgs[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ "${#missing[@]}" -gt 0 ]; then
  if [ "$(id -u)" -ne 0 ]; then
    echo "install-test-deps: not root, cannot apt-get install ${missing[*]}; those tests will skip" >&2
  else
    echo "install-test-deps: apt-get install ${missing[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  fi
fi

venvs="${MOCAP_VENV_DIR:-/var/tmp/open-mocap-venvs}"
mkdir -p "$venvs"
py="${PYTHON:-python3}"

# Headless Blender as a Python module, plus Zenoh's Python binding for the live add-on.
bpy_venv="$venvs/bpy"
if ! "$bpy_venv/bin/python" -c "import bpy, zenoh" >/dev/null 2>&1; then
  echo "install-test-deps: bpy==4.5.17 and eclipse-zenoh==1.10.2 into $bpy_venv (~950 MB)"
  "$py" -m venv "$bpy_venv"
  "$bpy_venv/bin/pip" install -q --disable-pip-version-check bpy==4.5.17 eclipse-zenoh==1.10.2
fi

# Reference implementations the tests compare against.
# vqf 2.1.2: the VQF authors' implementation (online VQF and offlineVQF), for mocap-fusion's and
# mocap-process's VQF tests.
ref_venv="$venvs/ref"
if ! "$ref_venv/bin/python" -c "import ahrs, numpy, scipy, bvh, vqf, qmt, importlib.metadata as m, sys; sys.exit(m.version('vqf') != '2.1.2' or m.version('qmt') != '0.2.4')" >/dev/null 2>&1; then
  echo "install-test-deps: ahrs==0.4.0, numpy, scipy, bvh==0.3, vqf==2.1.2 into $ref_venv"
  "$py" -m venv "$ref_venv"
  "$ref_venv/bin/pip" install -q --disable-pip-version-check ahrs==0.4.0 numpy scipy bvh==0.3 vqf==2.1.2 qmt==0.2.4
fi

# The Python package's tests (python/tests): pytest, Zenoh, MCAP, pandas, matplotlib, an OSC receiver,
# and a setuptools that builds wheels itself (≥ 70.1: the e2e test's `pip install --no-build-isolation
# ./python` fails with "invalid command 'bdist_wheel'" on the 65.5 a Python 3.11 venv starts with).
py_venv="$venvs/py"
if ! "$py_venv/bin/python" -c "import pytest, zenoh, mcap, pandas, matplotlib, pythonosc; from setuptools.command.bdist_wheel import bdist_wheel" >/dev/null 2>&1; then
  echo "install-test-deps: pytest, eclipse-zenoh==1.10.2, mcap, pandas, matplotlib, python-osc, setuptools>=70.1 into $py_venv"
  "$py" -m venv "$py_venv"
  "$py_venv/bin/pip" install -q --disable-pip-version-check pytest eclipse-zenoh==1.10.2 mcap pandas matplotlib python-osc "setuptools>=70.1"
fi

# Blender 3.4's own Python (3.10) imports the abi3 zenoh wheel from a folder holding only it.
zenoh_path="$venvs/zenoh-path"
mkdir -p "$zenoh_path"
ln -sfn "$("$bpy_venv/bin/python" -c 'import zenoh, os; print(os.path.dirname(zenoh.__file__))')" "$zenoh_path/zenoh"

env_lines="export MOCAP_BPY_PYTHON=$bpy_venv/bin/python
export AHRS_PYTHON=$ref_venv/bin/python
export MOCAP_REF_PYTHON=$ref_venv/bin/python
export MOCAP_PY_PYTHON=$py_venv/bin/python
export PYTHONPATH=$zenoh_path"
command -v blender >/dev/null && env_lines="$env_lines
export MOCAP_BLENDER=$(command -v blender)"
echo "$env_lines"
[ -n "$env_file" ] && echo "$env_lines" > "$env_file"
exit 0
