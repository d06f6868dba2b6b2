"""Socket-free codecs at the edge: the paper's frames (JSON), the UDP hand packets, the frame
conventions (WebXR / Unity -> robot) and the OpenXR hand topology. No sockets, no clock."""
