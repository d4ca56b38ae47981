"""The pieces every part of vlcdata (and vlcmodel) shares: the Episode record, frame sampling, frame resizing,
splits, errors, atomic file writes and config-derived CLI options. Nothing here knows a source or a format."""
