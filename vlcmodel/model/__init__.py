"""The critic: its modules (critic, backbones, towers, text side), devices and precision, checkpoints on disk."""
