"""Sources: where episodes come from (simulated or ingested). Each implements `vlcdata.pipeline.units.Source`:
`plan()` lists the work units, `read_unit(unit, writer)` reads one into the writer. Sources only read."""
