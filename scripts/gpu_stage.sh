#!/usr/bin/env bash
# Pack what a GPU machine without a package index needs (warp-lang, trimesh, the ROS 2 wheels
# for Python 3.12) into three parts of at most ~44 MB, so that each call's carry plus the working
# tree (about 11 MB) stays within the device's 64 MiB:
#   call 1 (carry .gpuw/A):  mkdir -p /tmp/w && cp .gpuw/A/* /tmp/w/
#   call 2 (carry .gpuw/B):  mkdir -p /tmp/w && cp .gpuw/B/* /tmp/w/
#   call 3 (carry .gpuw/C):  source .gpuw/C/unpack.sh && scripts/gpu_suite.sh all
# Needs the wheels staged by the workplace's gpu-wheels.sh (--ros) in .gpuwheels/ first.
# A device's Warp kernel cache (`scripts/gpu_suite.sh kernelcache`, saved as
# .gpucache/wcache.tar.xz, git-excluded) can travel with call 3 as well: unpack it with
# `mkdir -p ~/.cache/warp && tar -xJf .gpucache/wcache.tar.xz -C ~/.cache/warp` before the suite.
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
rm -rf .gpuw && mkdir -p .gpuw/A .gpuw/B .gpuw/C
size=$(stat -c %s "$work/site.tar.xz"); third=$(( (size + 2) / 3 ))
head -c "$third" "$work/site.tar.xz" > .gpuw/A/site-a1
head -c $(( 2 * third )) "$work/site.tar.xz" | tail -c +$(( third + 1 )) > .gpuw/B/site-a2  # (no SIGPIPE)
tail -c +$(( 2 * third + 1 )) "$work/site.tar.xz" > .gpuw/C/site-b
cp "$work/ros.tar.xz" .gpuw/B/
md5sum "$work/site.tar.xz" | cut -d' ' -f1 > .gpuw/C/site.md5
cat > .gpuw/C/unpack.sh <<'UNPACK'
# sourced on the GPU machine from the project root, after calls 1 and 2 left /tmp/w/site-a1,
# /tmp/w/site-a2 and /tmp/w/ros.tar.xz
# (a later call on the same warm machine finds them unpacked)
if [ ! -f /tmp/site/.unpacked ]; then
  cat /tmp/w/site-a1 /tmp/w/site-a2 .gpuw/C/site-b > /tmp/w/site.tar.xz
  test "$(md5sum /tmp/w/site.tar.xz | cut -d' ' -f1)" = "$(cat .gpuw/C/site.md5)" || { echo "site archive incomplete: repeat calls 1 and 2"; return 3; }
  mkdir -p /tmp/site && tar -xJf /tmp/w/site.tar.xz -C /tmp/site && tar -xJf /tmp/w/ros.tar.xz -C /tmp || return 3
  touch /tmp/site/.unpacked
fi
ros_sp=/tmp/rosp/lib/python3.12/site-packages
export PYTHONPATH="/tmp/site:$ros_sp:$PWD"
export LD_LIBRARY_PATH="/tmp/rosp/lib:$(ls -d "$ros_sp"/ros_*.libs | tr '\n' ':')${LD_LIBRARY_PATH:-}"
export AMENT_PREFIX_PATH=/tmp/rosp _ROS_WHEELS_BOOTSTRAP_COMPLETE=1
UNPACK
du -sh .gpuw/A .gpuw/B .gpuw/C
