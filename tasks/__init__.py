"""Newton tabletop tasks (RLBench-like), expert demonstrations and keyframes."""
