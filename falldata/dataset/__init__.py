"""Stage "store": the LeRobot-v3 dataset on disk.

`layout` (paths and encodings as named constants, atomic writes), `storage` (local or
pyarrow-filesystem IO), `writer` (episode results -> shard tables;
`DatasetWriter` creates, resumes and repairs a dataset), `manifest`
(info.json, falldata.json, stats), `reader` (open and read a dataset), `validate`
(`falldata validate`).
"""
