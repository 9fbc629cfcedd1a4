from setuptools import find_packages, setup

with open("README.md", encoding="utf-8") as f:
    long_description = f.read()

setup(
    name="sb3-cbear",
    version="0.1.0",
    description="Classification-BEAR, BEAR and HybridBEAR offline RL algorithms for Stable-Baselines3",
    long_description=long_description,
    long_description_content_type="text/markdown",
    packages=find_packages(include=["sb3_cbear", "sb3_cbear.*"]),
    package_data={"sb3_cbear": ["hyperparams/*.yml", "assets/*.hdf5", "py.typed"]},
    python_requires=">=3.10",
    install_requires=[
        "stable-baselines3>=2.9,<3",
        "torch>=2.8",
        # the mujoco extra brings imageio, which gymnasium's MuJoCo envs import at make() time: with plain
        # "gymnasium" + "mujoco", gym.make("HalfCheetah-v5") fails on a fresh install (ModuleNotFoundError)
        "gymnasium[mujoco]>=1.0",
        "mujoco>=3.0",
        "numpy>=1.24",
        "scipy>=1.10",
        "pandas>=2.0",
        "h5py>=3.8",
        "minari>=0.5",
        "pillow",  # minari imports PIL when it writes a dataset
        "pyyaml>=6.0",
        "matplotlib>=3.7",
        "tensorboard>=2.14",
        "tqdm",
        "rich",
        "optuna>=4",  # train --optimize (issue 11); brings SQLAlchemy, the default SQLite study storage included
    ],
    extras_require={
        # moviepy and pygame: the tests of `enjoy --record-video` run with them (and skip without); onnx and onnxscript:
        # the ONNX export test; pytest-xdist: pytest.ini runs the suite on 2 workers (-n 2)
        "tests": ["pytest>=7", "pytest-timeout", "pytest-xdist>=3", "moviepy>=1.0", "pygame>=2.1", "onnx>=1.16",
                  "onnxscript>=0.2"],
        # `sb3-cbear export --format onnx`: torch's exporter writes the file with onnxscript
        "onnx": ["onnx>=1.16", "onnxscript>=0.2"],
        # `sb3-cbear enjoy --record-video`: gymnasium's RecordVideo writes MP4 with moviepy; the classic-control envs
        # (Pendulum, MountainCarContinuous) render rgb_array frames with pygame; MuJoCo envs render with mujoco itself
        "video": ["moviepy>=1.0", "pygame>=2.1"],
        # a PostgreSQL study storage (--storage postgresql://...): SQLAlchemy 2.1 reads postgresql:// with psycopg 3,
        # SQLAlchemy 2.0 with psycopg2
        "tune-postgres": ["psycopg[binary]>=3.1", "psycopg2-binary>=2.9"],
        # the documentation site (docs/, built by tests/test_docs.py): Sphinx with autodoc, the furo theme, MyST for
        # the Markdown pages and sphinx-argparse for the CLI reference generated from the real parser
        "docs": ["sphinx>=7", "furo>=2024.1", "myst-parser>=3", "sphinx-argparse>=0.5"],
    },
    entry_points={"console_scripts": ["sb3-cbear=sb3_cbear.cli:main"]},
)
