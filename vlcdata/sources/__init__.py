"""Sources: one module per origin of episodes (simulated or ingested); each only reads and yields Episodes."""
