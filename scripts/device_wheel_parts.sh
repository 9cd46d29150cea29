#!/usr/bin/env bash
# Pack warp-lang (and the few pure-Python wheels the GPU scripts need) into parts small enough for
# the device tool's calls (64 MiB of working tree each), into the git-ignored .whlparts/.
# The wheel is ~150 MB; without its examples and tests, repacked with xz, it is ~100 MB: two parts.
#
#   bash scripts/device_wheel_parts.sh            # here, once (about 4 minutes on 2 cores)
#   call 1 (carry .whlparts/xa):  mkdir -p /tmp/wp && cp .whlparts/xa/* /tmp/wp/
#   call 2, within the machine's idle time (carry .whlparts/xb .whlparts/small and what the run needs):
#       cp .whlparts/xb/* /tmp/wp/ && mkdir -p /tmp/site && cat /tmp/wp/part.* | xz -d | tar xf - -C /tmp/site &&
#       python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whlparts/small/*.whl &&
#       export PYTHONPATH=/tmp/site:$PWD ...
set -euo pipefail
cd "$(dirname "$0")/.."
WARP=${WARP_VERSION:-$(python -c "import warp; print(warp.__version__)")}
SMALL=${SMALL_WHEELS:-"meshio rich markdown-it-py mdurl pygments trimesh"}
grep -qx '/.whlparts/' .git/info/exclude 2>/dev/null || echo '/.whlparts/' >> .git/info/exclude
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 -d "$tmp" "warp-lang==$WARP"
mkdir -p "$tmp/site"
(cd "$tmp/site" && unzip -q "$tmp"/warp_lang-*.whl && rm -rf warp/examples warp/tests)
tar cf - -C "$tmp/site" . | xz -T2 -8 > "$tmp/warp.tar.xz"
rm -rf .whlparts && mkdir -p .whlparts/xa .whlparts/xb .whlparts/small
(cd "$tmp" && split -b 50M warp.tar.xz part.)
mv "$tmp/part.aa" .whlparts/xa/ && mv "$tmp/part.ab" .whlparts/xb/
if [ -e "$tmp/part.ac" ]; then  # a larger wheel: a third call
    mkdir -p .whlparts/xc && mv "$tmp"/part.a[c-z] .whlparts/xc/
    echo "the packed wheel needs more than two parts: copy .whlparts/xc in a call of its own too" >&2
fi
for p in $SMALL; do
    v=$(python -m pip show "$p" 2>/dev/null | awk '/^Version/{print $2}')
    python -m pip download -q --no-deps -d .whlparts/small "$p${v:+==$v}"
done
du -sh .whlparts/*
