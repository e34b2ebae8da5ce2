# Sourced by bench/gpu.sh and bench/gpu_budget.sh from the repo root on the lent machine: mgwarp's package layout linked
# under $HOME/pkg (no editable install there) and the environment for the wheels installed under $HOME/site.
mkdir -p "$HOME/pkg/mgwarp"
for f in mgwarp/*; do ln -sfn "$PWD/$f" "$HOME/pkg/mgwarp/"; done
for d in kernels tasks cli configs; do ln -sfn "$PWD/$d" "$HOME/pkg/mgwarp/$d"; done
export PYTHONPATH=$HOME/site:$HOME/pkg HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=16
export PATH=$HOME/site/bin:$PATH
