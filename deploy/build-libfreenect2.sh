#!/usr/bin/env bash
# Build and install libfreenect2 (Kinect v2 driver) from source, then the pylibfreenect2 wrapper.
#
#   sudo deploy/build-libfreenect2.sh [--prefix /usr/local] [--ref v0.2.1] [--python PATH] [--no-python]
#
# No wheel and no Debian package ships libfreenect2 (Debian only has libfreenect for the
# Kinect v1), and pylibfreenect2 builds only against an installed libfreenect2. Depth decoding
# uses the CPU pipeline unless OpenGL/OpenCL dev packages are present. The Kinect v2 needs a
# USB 3 host controller and its own power adapter. Idempotent: an existing checkout is reused.
set -euo pipefail

PREFIX=/usr/local
REF=v0.2.1
PYTHON=${PYTHON:-python3}
WITH_PYTHON=1
SRC=${SRC:-/usr/local/src/libfreenect2}
while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) PREFIX=$2; shift 2 ;;
    --ref) REF=$2; shift 2 ;;
    --python) PYTHON=$2; shift 2 ;;
    --no-python) WITH_PYTHON=0; shift ;;
    -h|--help) sed -n '2,10p' "$0"; exit 0 ;;
    *) echo "unknown option: $1 (see --help)" >&2; exit 2 ;;
  esac
done

if [ "$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi

echo "== build dependencies (Debian/Ubuntu)"
$SUDO apt-get update -qq
$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
  git build-essential cmake pkg-config libusb-1.0-0-dev libturbojpeg0-dev libglfw3-dev ocl-icd-opencl-dev

echo "== libfreenect2 $REF -> $PREFIX"
if [ ! -d "$SRC/.git" ]; then
  $SUDO mkdir -p "$(dirname "$SRC")"
  $SUDO git clone --depth 1 --branch "$REF" https://github.com/OpenKinect/libfreenect2.git "$SRC"
fi
$SUDO cmake -S "$SRC" -B "$SRC/build" -DCMAKE_BUILD_TYPE=Release -DCMAKE_INSTALL_PREFIX="$PREFIX" \
  -DENABLE_CXX11=ON -DBUILD_EXAMPLES=ON
$SUDO cmake --build "$SRC/build" -j "$(nproc)"
$SUDO cmake --install "$SRC/build"
$SUDO ldconfig

# non-root access to the Kinect v2 (USB ids 045e:02c4 / 045e:02d8)
if [ -f "$SRC/platform/linux/udev/90-kinect2.rules" ]; then
  $SUDO install -m 644 "$SRC/platform/linux/udev/90-kinect2.rules" /etc/udev/rules.d/90-kinect2.rules
  $SUDO udevadm control --reload-rules 2>/dev/null || true
fi

if [ "$WITH_PYTHON" = 1 ]; then
  echo "== pylibfreenect2 for $PYTHON"
  LIBFREENECT2_INSTALL_PREFIX="$PREFIX" "$PYTHON" -m pip install "cython<3" numpy
  LIBFREENECT2_INSTALL_PREFIX="$PREFIX" "$PYTHON" -m pip install --no-build-isolation "pylibfreenect2>=0.1.4"
fi

echo "== done. Check with: $PREFIX/bin/Protonect (a Kinect attached) and: arborseg probe"
