"""Moved to `vlcdata.formats.webdataset.reader`; this name stays until the modules outside vlcdata that import it
switch."""

from vlcdata.formats.webdataset.reader import TarEpisode, decode_jpeg, iter_stored, iter_tar_samples

StoredEpisode = TarEpisode  # the WebDataset class; the protocol every format shares is vlcdata.formats.base

__all__ = ["StoredEpisode", "TarEpisode", "decode_jpeg", "iter_stored", "iter_tar_samples"]
