"""Experiments: everything that runs the rig for a purpose — gait tuning, the physical-limit
(ceiling) search, target-field generation, campaigns, physics validation, benchmarks and
the Gymnasium environment over the deployed gait pipeline. Above every other layer but the CLI."""
