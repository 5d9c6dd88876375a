#!/usr/bin/env bash
# The two speed targets measured on an accelerator, in one short run on a machine with a
# GPU, its preinstalled JAX with CUDA, numpy, optax and pillow, and no network, where a
# call's time is scarce.
#
# Here, once, the two packages jaxppg needs that the machine lacks, as wheels for its Python:
#   echo /.whl/ >> .git/info/exclude
#   .venv/bin/python -m pip download --no-deps --only-binary=:all: --python-version 3.12 \
#       --implementation cp --platform manylinux_2_28_x86_64 -d .whl OpenEXR==3.5.3 trimesh==5.2.5
# and the Mitsuba 3 references in out/ (benchmarks/guiding.py makes them here). Then the
# device tool's run, with carry [".whl", "out"] and timeout_s 540:
#   bash benchmarks/device_check.sh
# Each step has its own time limit, so a slow one leaves the others' figures; the log is
# also written to $OUT/device_check.log when $OUT is set. What it prints:
#   1. JAX's version and devices;
#   2. benchmarks/sdtree.py: samples + pdfs and records per second against Cornell-box ray
#      casts per second (target: record and sample cost per vertex below one ray cast);
#   3. benchmarks/guiding.py on the easy box, `improved` against PT at 256, 1024 and 4096 spp
#      (target: within 1.2x of PT's relMSE at equal time, with the spp budget and with a
#      time budget; cost per sample), row by row, so that the budgets done before the time
#      limit are there.
set -uo pipefail
cd "$(dirname "$0")/.."
log=${OUT:-/tmp}/device_check.log
if [ -d .whl ]; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target /tmp/jaxppg-site .whl/*.whl || exit 1
    export PYTHONPATH=/tmp/jaxppg-site:$PWD
else
    export PYTHONPATH=$PWD
fi
export PYTHONUNBUFFERED=1 JAXPPG_CACHE_DIR=
step() {   # step SECONDS COMMAND...: run it with a time limit, its output into the log
    local limit=$1; shift
    echo "== $* (limit ${limit} s)"
    timeout "$limit" "$@" 2>&1 | grep -v -i "warning"
    local rc=${PIPESTATUS[0]}
    [ "$rc" -eq 0 ] || echo "== exit status $rc (124: over its time limit)"
}
{
    step 60 python3 -c "import jax; print('jax', jax.__version__, jax.devices())"
    step 120 python3 benchmarks/sdtree.py
    step 330 python3 benchmarks/guiding.py --scenes cornell-box:always --spp 256 1024 4096 --methods improved
} 2>&1 | tee "$log"
