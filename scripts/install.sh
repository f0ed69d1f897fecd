#!/usr/bin/env bash
# Installs everything hpcepm needs into ./.venv, idempotently.
#   - system MPI + parallel HDF5: Debian packages when missing (as root), or the loaded cluster modules
#     when HPCEPM_SYSTEM_DEPS=modules (then set HDF5_DIR to the parallel HDF5 prefix and have mpicc on PATH);
#   - mpi4py and h5py are built from source against that MPI/HDF5; the built wheels are cached outside
#     the clone ($HPCEPM_WHEEL_CACHE, default ~/.cache/hpcepm/wheels) so fresh clones reuse them.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}
CACHE=${HPCEPM_WHEEL_CACHE:-$HOME/.cache/hpcepm/wheels}
DEPS=${HPCEPM_SYSTEM_DEPS:-apt}
H5PY_VERSION=${H5PY_VERSION:-3.15.1}
MPI4PY_VERSION=${MPI4PY_VERSION:-4.1.2}
log() { echo "[install] $*" >&2; }
# Compiler processes for the source builds: h5py's ~25 extension modules compile in parallel through
# setuptools' build_ext --parallel, set by a distutils config file (DIST_EXTRA_CONFIG) because pip wheel
# has no portable way to pass a build_ext option. mpi4py is one large C file: nothing to split.
JOBS=${HPCEPM_BUILD_JOBS:-$(nproc 2>/dev/null || echo 2)}

if [ "$DEPS" = apt ]; then
  HDF5_DIR=${HDF5_DIR:-/usr/lib/x86_64-linux-gnu/hdf5/openmpi}
  need=()
  command -v mpirun >/dev/null 2>&1 || need+=(openmpi-bin)
  command -v mpicc >/dev/null 2>&1 || need+=(libopenmpi-dev)
  [ -e "$HDF5_DIR/include/hdf5.h" ] || need+=(libhdf5-openmpi-dev)
  command -v pkg-config >/dev/null 2>&1 || need+=(pkg-config)
  if [ ${#need[@]} -gt 0 ]; then
    log "apt-get install ${need[*]}"
    if [ "$(id -u)" != 0 ]; then echo "install: need root to apt-get install ${need[*]}" >&2; exit 2; fi
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq "${need[@]}" >/dev/null
  fi
else
  : "${HDF5_DIR:?set HDF5_DIR to the parallel HDF5 install prefix (module show hdf5)}"
  command -v mpicc >/dev/null || { echo "install: mpicc not on PATH (load your MPI module)" >&2; exit 2; }
fi

stamp="$VENV/.hpcepm-installed"
want="$(cat pyproject.toml scripts/install.sh | sha256sum | cut -c1-16)-$H5PY_VERSION-$MPI4PY_VERSION"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && "$VENV/bin/python" -c 'import h5py, sys; sys.exit(0 if h5py.get_config().mpi else 1)' 2>/dev/null; then
  log "up to date ($VENV)"
  "$VENV/bin/python" -m hpcepm.model.warmup  # a changed model (git pull) compiles here, not in a campaign
  exit 0
fi

[ -x "$VENV/bin/python" ] || { log "creating $VENV"; "$PYTHON" -m venv "$VENV"; }
PIP="$VENV/bin/python -m pip"
$PIP install -q --upgrade pip 'setuptools>=77' wheel 'cython>=3' pkgconfig numpy

mkdir -p "$CACHE"
abi="$($VENV/bin/python -c 'import sys;print(f"cp{sys.version_info[0]}{sys.version_info[1]}")')"
mpitag="$(mpicc --showme:version 2>/dev/null | tr -cd '[:alnum:].' | cut -c1-40 || echo mpi)"
tagdir="$CACHE/$abi-$mpitag-$(echo "$HDF5_DIR" | sha256sum | cut -c1-8)"
mkdir -p "$tagdir"
# The binary (wheel) dependencies install while mpi4py compiles on one core: the build runs in pip's
# isolated build environment, so the two never touch the same files.
deps="$("$VENV/bin/python" - <<'PY'
import tomllib
p = tomllib.load(open("pyproject.toml", "rb"))["project"]
reqs = p["dependencies"] + [r for extra in ("analysis", "test") for r in p["optional-dependencies"][extra]]
print(" ".join(r for r in reqs if not r.lower().startswith(("mpi4py", "h5py"))))
PY
)"
log "installing the wheel dependencies ($deps) beside the source builds"
# shellcheck disable=SC2086
$PIP install -q $deps &
deps_pid=$!
if ! ls "$tagdir"/mpi4py-"$MPI4PY_VERSION"-*.whl >/dev/null 2>&1; then
  log "building mpi4py $MPI4PY_VERSION against $(command -v mpicc)"
  CC=mpicc $PIP wheel -q --no-deps --no-binary=mpi4py -w "$tagdir" "mpi4py==$MPI4PY_VERSION"
fi
wait "$deps_pid" || { echo "install: pip install of the wheel dependencies failed" >&2; exit 1; }
$PIP install -q --no-deps "$tagdir"/mpi4py-"$MPI4PY_VERSION"-*.whl
if ! ls "$tagdir"/h5py-"$H5PY_VERSION"-*.whl >/dev/null 2>&1; then
  log "building h5py $H5PY_VERSION against parallel HDF5 in $HDF5_DIR (a few minutes, once)"
  cfg="$(mktemp)"
  printf '[build_ext]\nparallel = %s\n' "$JOBS" > "$cfg"
  log "  (compiling with $JOBS processes; HPCEPM_BUILD_JOBS sets it)"
  CC=mpicc HDF5_MPI=ON HDF5_DIR="$HDF5_DIR" DIST_EXTRA_CONFIG="$cfg" $PIP wheel -q --no-deps --no-binary=h5py \
    --no-build-isolation -w "$tagdir" "h5py==$H5PY_VERSION" || { rm -f "$cfg"; exit 1; }
  rm -f "$cfg"
fi
$PIP install -q --no-deps "$tagdir"/h5py-"$H5PY_VERSION"-*.whl
$PIP install -q -e ".[analysis,test]"
"$VENV/bin/python" -c 'import h5py, mpi4py; assert h5py.get_config().mpi, "h5py built without MPI"; print("[install] h5py", h5py.__version__, "HDF5", h5py.version.hdf5_version, "mpi4py", mpi4py.__version__)'
echo "$want" > "$stamp"
# the engine's kernels into numba's cache (~1 min once), so the first campaign does not sit silent
"$VENV/bin/python" -m hpcepm.model.warmup
