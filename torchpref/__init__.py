"""torchpref: batch active preference-based learning of reward functions in PyTorch."""
