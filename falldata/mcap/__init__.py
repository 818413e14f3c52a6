"""Episodes as MCAP files (Foxglove schemas) that third-party readers open.

schema (format, topics, JSON Schemas, file names), scene (floor and foot-trip geometry),
poses (quaternions, /tf pose chaining), export (the writer), read (validation and decoding).
"""
