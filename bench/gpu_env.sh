# Sourced by bench/gpu.sh and bench/gpu_budget.sh from the repo root on the lent machine: mgwarp's package layout linked
# under $HOME/pkg (no editable install there) and the environment for the wheels installed under $HOME/site.
# link_layout TREE DEST: the package layout of the source tree TREE (mgwarp/ plus the top-level kernels, tasks, cli, configs)
# under DEST/mgwarp
link_layout() {
  mkdir -p "$2/mgwarp"
  for f in "$1"/mgwarp/*; do ln -sfn "$f" "$2/mgwarp/"; done
  for d in kernels tasks cli configs; do ln -sfn "$1/$d" "$2/mgwarp/$d"; done
}
link_layout "$PWD" "$HOME/pkg"
export PYTHONPATH=$HOME/site:$HOME/pkg HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=16
export PATH=$HOME/site/bin:$PATH
