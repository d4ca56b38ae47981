"""Evaluations of the critic: as an RL reward (SAC), model-based ranking, offline metrics, figures."""
