#!/usr/bin/env bash
# On the lent machine: join the staged wheel parts copied to $HOME/gw (part0..partN + TAR.sha256, see bench/gpu_budget.sh's
# header for the list), verify the tar and every wheel, and install them under $HOME/site (sourced paths: bench/gpu_env.sh).
set -euo pipefail
cd "$HOME/gw"
cat $(ls part* | sort -V) > wheels.tar
sha256sum -c --quiet TAR.sha256
tar -xf wheels.tar
sha256sum -c --quiet SHA256SUMS
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$HOME/site" ./*.whl
echo "installed $(ls ./*.whl | wc -l) wheels under $HOME/site"
