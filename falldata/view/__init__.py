"""Stage "view": an episode in Rerun (`viewer`), and the dataset's HTML report (`report`).

`viewer.view_episode` is built from episode (loading, MCAP or dataset), meshes (the robot's
visual geoms and poses), geometry (numpy mesh math, STL), prediction (label band, predictor
P(falling)), rerun_log (what is logged), blueprint (the layout) and sinks (file, viewer).
"""
