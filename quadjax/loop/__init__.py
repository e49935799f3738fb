"""The closed loop: the step that wires the models, the block-scan rollout, the metrics
table computed in the graph, a flight's random inputs, the paper's scenarios and the
checks of whole parameter sets."""
