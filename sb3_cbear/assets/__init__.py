"""Package data: the embedded default dataset.

``pendulum-medium.hdf5`` is a Pendulum-v1 dataset of medium quality (100K transitions, D4RL HDF5 layout,
gzip) recorded by ``sb3-cbear collect`` from an SB3 SAC checkpoint with epsilon = 0.1 random actions. Its
provenance (command line, seed, behavior return, random and expert returns) is in the file's attributes:
``sb3-cbear info $(python -c "from sb3_cbear.assets import default_dataset_path; print(default_dataset_path())")``.
"""

from __future__ import annotations

import os

DEFAULT_DATASET_NAME = "pendulum-medium.hdf5"
DEFAULT_ENV_ID = "Pendulum-v1"


def default_dataset_path() -> str:
    """Absolute path of the embedded default dataset (Pendulum-v1, medium, 100K transitions).

    :raises FileNotFoundError: when the package was installed without its data files.
    """
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), DEFAULT_DATASET_NAME)
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"the embedded dataset {DEFAULT_DATASET_NAME} is missing from {os.path.dirname(path)} "
            "(was the package installed without its package data?)"
        )
    return path
