"""Models: the frozen proposal detector, the Siamese head and their Lightning training."""
