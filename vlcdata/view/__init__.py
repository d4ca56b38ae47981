"""`vlcdata view`: a static HTML report of a dataset (and of a critic's scores on it) that opens from disk.

`source` reads a dataset directory (WebDataset or LeRobot, ours or a foreign LeRobot one) into a bounded,
per-task sample of episodes; `critic` scores them with vlcmodel's scorer (imported only with --critic);
`analysis` ranks and finds mistakes in the scores (pure functions); `html` renders pages; `report` writes
the report directory atomically. Nothing here is served or fetched: every asset is a file beside the pages.
"""
