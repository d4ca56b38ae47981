"""vlcdata: robot videos -> video-caption shards (WebDataset or LeRobot v3.0)."""

__version__ = "0.1.0"
