"""RL fine-tuning math: named reward terms and their placement on tokens, scoring sampled plans into rollouts,
the padded batch and LR schedule, the REINFORCE + baseline + KL loss, and the process-free update."""
