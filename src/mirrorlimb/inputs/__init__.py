"""The input side of the core, socket-free: the ``InputHub`` (newest sample per stream, with
stats and the raw sink for recording) and the stream-level ingest of decoded WebXR payloads and
UDP hand packets (loss, reorder and replay checks). The transports feed it; so does replay."""
