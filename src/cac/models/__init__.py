"""Neural networks: MLPs, the learned dynamics model, the contraction metric generator."""
