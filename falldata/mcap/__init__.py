"""Episodes as MCAP files (Foxglove schemas) that third-party readers open."""
