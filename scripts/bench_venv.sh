# Sourced by the peer benchmarks (bench_surface.sh, bench_fuser.sh): sets $venv to the
# bench venv outside the clone (TJY_BENCH_VENV, default ~/.cache/tjyroad/bench-venv) and
# installs the pip packages given as arguments into it; Open3D's wheel needs libusb-1.0
# from Debian, installed when running as root.
venv="${TJY_BENCH_VENV:-$HOME/.cache/tjyroad/bench-venv}"
if [[ ! -x "$venv/bin/python" ]]; then
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check "$@"
if [[ "$(id -u)" == "0" ]] && ! ldconfig -p | grep -q libusb-1.0; then
  apt-get install -y -q libusb-1.0-0 >/dev/null
fi
