"""Files: npz/json reading and atomic writing, streamed arrays, signal handling."""
