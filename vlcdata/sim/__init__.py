"""Simulators shared by the data generators and the evaluators (today: Meta-World)."""
