"""Recordings: the on-disk format of a demonstration, its writer and reader, sensor noise,
and the demonstration synthesizer."""
