#!/usr/bin/env bash
# Build, here and with no GPU, every git-ignored input that scripts/device_session.sh carries to the
# GPU machine, skipping those already present: warp-lang in two parts (.whlparts/, from
# device_wheel_parts.sh), the shared trunk mesh (.shared/meshes/), the trunks' static equilibria
# (.gpu/eq/, so that no Newton solve runs while the GPU is held) and the CUDA kernel cache
# (.gpu/kcache.tar.xz, so that none of the plans' kernels compiles there). A fresh checkout has none
# of them; on this 2-core CPU the whole takes about 15 minutes (the 100k-tet equilibrium ~4 min,
# the kernels ~8 min).
#
#   . .venv/bin/activate && bash scripts/device_prepare.sh          # FORCE=1 rebuilds everything
#
# After changing a kernel, rebuild the cache (FORCE=1, or delete .gpu/kcache.tar.xz): the carried
# modules are named by their kernels' hashes, so a changed kernel would compile on the GPU machine.
set -euo pipefail
cd "$(dirname "$0")/.."
SHARED=${WARPSOFT_SHARED:-../shared}
EQ_KEYS=${EQ_KEYS:-"700 1550 1k-tets 20k-tets 100k-tets"}
PLANS=${PLANS:-"batch breakdown single large tests"}
force=${FORCE:-0}
for d in /.whlparts/ /.gpu/ /.shared/; do
    grep -qx "$d" .git/info/exclude 2>/dev/null || echo "$d" >> .git/info/exclude
done
if [ "$force" = 1 ] || [ ! -f .whlparts/xa/part.aa ] || [ ! -f .whlparts/xb/part.ab ]; then
    bash scripts/device_wheel_parts.sh
fi
if [ ! -f .shared/meshes/softrobots-trunk/trunk_cables.json ]; then
    [ -d "$SHARED/meshes/softrobots-trunk" ] || { echo "no $SHARED/meshes/softrobots-trunk (set WARPSOFT_SHARED)" >&2; exit 2; }
    mkdir -p .shared/meshes && cp -r "$SHARED/meshes/softrobots-trunk" .shared/meshes/
fi
[ "$force" = 1 ] && rm -rf .gpu/eq
# equilibrium_positions() solves a trunk only when .gpu/eq has no file of its shape
PYTHONPATH=.:scripts python - $EQ_KEYS <<'EOF'
import sys, time
from bench_gpu import equilibrium_positions, robot_for
for key in sys.argv[1:]:
    t = time.perf_counter()
    robot = robot_for(key)
    equilibrium_positions(robot, key, ".gpu/eq")
    print(f"equilibrium {key}: {robot.num_nodes} nodes, {time.perf_counter() - t:.1f} s", flush=True)
EOF
if [ "$force" = 1 ] || [ ! -f .gpu/kcache.tar.xz ]; then
    cache=$(mktemp -d)
    trap 'rm -rf "$cache"' EXIT
    # shellcheck disable=SC2086
    PYTHONPATH=.:scripts python scripts/precompile_cuda.py --cache "$cache" --plans $PLANS \
        --out .gpu/kcache.tar.xz --equilibrium-cache .gpu/eq | tail -n 3
fi
ls -la .whlparts/xa .whlparts/xb .gpu/kcache.tar.xz .gpu/eq
