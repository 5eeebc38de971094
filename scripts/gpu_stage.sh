#!/usr/bin/env bash
# Pack what a GPU machine without a package index needs (warp-lang, trimesh, the ROS 2 wheels
# for Python 3.12) into two xz parts of ~55 MB each, so a two-call device session can carry it:
#   call 1 (carry .gpuw/1):  mkdir -p /tmp/w && cp .gpuw/1/* /tmp/w/
#   call 2 (carry .gpuw/2):  source .gpuw/2/unpack.sh && scripts/gpu_suite.sh all
# Needs the wheels staged by the workplace's gpu-wheels.sh (--ros) in .gpuwheels/ first.
# .gpuw/ is kept out of git (.git/info/exclude).
set -euo pipefail
cd "$(dirname "$0")/.."
test -f .gpuwheels/3/install.sh -a -f .gpuwheels/4/install.sh || { echo "stage .gpuwheels first (gpu-wheels.sh --ros)"; exit 2; }
grep -qxF '/.gpuw/' .git/info/exclude 2>/dev/null || echo '/.gpuw/' >> .git/info/exclude
work="$(mktemp -d)"; trap 'rm -rf "$work"' EXIT
mkdir -p "$work/site" "$work/rosp/lib/python3.12/site-packages"
cat .gpuwheels/1/part-* .gpuwheels/2/part-* .gpuwheels/3/part-* > "$work/warp.whl"
(cd "$work/site" && unzip -q ../warp.whl -x 'warp/examples/*' 'warp/tests/*')
(cd "$work/site" && unzip -q -o "$OLDPWD"/.gpuwheels/3/trimesh-*.whl)
# ROS wheels into a prefix as pip --prefix would lay them out (.data/data -> prefix, the rest
# -> site-packages), so the shared libraries under lib/ survive
sp="$work/rosp/lib/python3.12/site-packages"
for w in .gpuwheels/4/*.whl; do
  d="$work/unz/$(basename "$w" .whl)"; mkdir -p "$d"; unzip -q -o "$w" -d "$d"
  for dd in "$d"/*.data; do
    [ -d "$dd" ] || continue
    [ -d "$dd/data" ] && cp -a "$dd/data/." "$work/rosp/"
    for k in purelib platlib; do [ -d "$dd/$k" ] && cp -a "$dd/$k/." "$sp/"; done
    rm -rf "$dd"
  done
  cp -a "$d/." "$sp/"
done
rm -rf "$work/rosp/include"
tar -cf - -C "$work/site" . | xz -T0 -9 > "$work/site.tar.xz"
tar -cf - -C "$work" rosp | xz -T0 -9 > "$work/ros.tar.xz"
rm -rf .gpuw && mkdir -p .gpuw/1 .gpuw/2
head -c 55500000 "$work/site.tar.xz" > .gpuw/1/site-a
tail -c +55500001 "$work/site.tar.xz" > .gpuw/2/site-b
cp "$work/ros.tar.xz" .gpuw/2/
md5sum "$work/site.tar.xz" | cut -d' ' -f1 > .gpuw/2/site.md5
cat > .gpuw/2/unpack.sh <<'UNPACK'
# sourced on the GPU machine from the project root, after call 1 left /tmp/w/site-a
cat /tmp/w/site-a .gpuw/2/site-b > /tmp/w/site.tar.xz
test "$(md5sum /tmp/w/site.tar.xz | cut -d' ' -f1)" = "$(cat .gpuw/2/site.md5)" || { echo "site archive incomplete: repeat call 1"; return 3; }
mkdir -p /tmp/site && tar -xJf /tmp/w/site.tar.xz -C /tmp/site && tar -xJf .gpuw/2/ros.tar.xz -C /tmp || return 3
ros_sp=/tmp/rosp/lib/python3.12/site-packages
export PYTHONPATH="/tmp/site:$ros_sp:$PWD"
export LD_LIBRARY_PATH="/tmp/rosp/lib:$(ls -d "$ros_sp"/ros_*.libs | tr '\n' ':')${LD_LIBRARY_PATH:-}"
export AMENT_PREFIX_PATH=/tmp/rosp _ROS_WHEELS_BOOTSTRAP_COMPLETE=1
UNPACK
du -sh .gpuw/1 .gpuw/2
