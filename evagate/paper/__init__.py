"""The paper's small worked examples: gridworld policies, soft predictability, tabular MDPs."""
