#!/usr/bin/env bash
# The rasterizer's GPU A/B after issue 28 item 7 (the rasterizer split into files of one kind each): the tree before it
# (105fb13) against this tree, in the same call, alternated twice, with bench/splat.py (ours only, no dense reference).
#
# Here, once (all git-ignored):
#   git archive 105fb13 | (rm -rf .oldtree && mkdir .oldtree && tar -x -C .oldtree)
#   pip download -q --no-deps --only-binary=:all: --python-version 3.12 --platform manylinux_2_28_x86_64 -d /tmp/w warp-lang==1.19.0
#   (cd /tmp/w && sha256sum *.whl > SHA256SUMS && tar -cf /tmp/wheels.tar *.whl SHA256SUMS)
#   split -b 50M -d -a 2 /tmp/wheels.tar /tmp/wpart; for k in 0 1 2; do mkdir -p .gpuwheels/p$k; mv /tmp/wpart0$k .gpuwheels/p$k/; done
#   (and '/.gpuwheels/', '/.oldtree/' in .git/info/exclude)
# Device calls, back to back: for K = 0, 1: run(command="mkdir -p $HOME/gw && cp .gpuwheels/pK/* $HOME/gw/",
# carry=[".gpuwheels/pK"]); then run(command="cp .gpuwheels/p2/* $HOME/gw/ && bash bench/raster_ab.sh",
# carry=[".gpuwheels/p2", ".oldtree"]). Logs in $OUT/splat_{old,new}_{1,2}.log.
set -uo pipefail
(cd "$HOME/gw" && cat wpart* > all.tar && tar -xf all.tar && sha256sum -c --quiet SHA256SUMS \
  && pip install -q --no-index --no-deps --target "$HOME/site" ./*.whl) || exit 3
source bench/gpu_env.sh  # links this tree under $HOME/pkg
link_layout "$PWD/.oldtree" "$HOME/pkg-old"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
for r in 1 2; do
  for t in old new; do
    if [ "$t" = old ]; then p=$HOME/site:$HOME/pkg-old; s=$PWD/.oldtree/bench/splat.py; else p=$HOME/site:$HOME/pkg; s=$PWD/bench/splat.py; fi
    (cd /tmp && PYTHONPATH=$p python "$s" --device cuda --skip gsplat,gswarp --no-ref) > "$OUT/splat_${t}_$r.log" 2>&1
    echo "== $t round $r (rc=$?)"; grep -v '^\s*$' "$OUT/splat_${t}_$r.log" | tail -n 12
  done
done
