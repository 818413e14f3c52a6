"""falldata: simulated Unitree G1 fall trajectories, labels, predictors and damage metrics.

Data flows one way: simulate -> record -> store -> label -> learn -> protect -> view.
"""

__version__ = "0.2.0"

#: Version of the on-disk dataset layout (meta/falldata.json, column set, units).
SCHEMA_VERSION = "1.1"
