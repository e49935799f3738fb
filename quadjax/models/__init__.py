"""Core models: one physical or algorithmic part each (plant, observer, fuzzy systems,
Dryden wind, sensors, references, battery, controllers), as pure batch-last functions."""
