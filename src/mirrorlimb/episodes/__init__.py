"""MCAP episodes: topics and schemas, the writer thread, the reader, replay and summaries."""
