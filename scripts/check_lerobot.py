"""LeRobot compatibility check, run by scripts/check_lerobot.sh inside .venv-lerobot.

    python scripts/check_lerobot.py patch-torchvision
    python scripts/check_lerobot.py read DATASET_DIR --episodes N

`read` opens a falldata dataset with lerobot's own `LeRobotDataset` (offline), checks the
manifest it parsed (codebase version, episode and frame counts, fps, episode lengths,
stats), iterates every frame, checks every feature's shape and dtype on a frame of the
last shard against the Parquet files, and prints one line `PASS: lerobot X.Y.Z ...`.
Any mismatch prints `FAIL: ...` and exits 1. Only pyarrow and numpy are used besides
lerobot (both come with lerobot's `datasets` dependency); falldata is not imported.

`patch-torchvision` makes PyPI's torchvision importable beside a CPU-only torch (see
`patch_torchvision`); it changes nothing where torchvision's compiled ops load.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

# torchvision 0.28's _meta_registrations.py guards every fake-kernel registration with
# `torchvision.extension._has_ops()` (via its register_meta helper) except these two.
_UNGUARDED = [f'@torch.library.register_fake("torchvision::{op}")\n' for op in ("nms", "qnms")]
_GUARDED = ('@(torch.library.register_fake("torchvision::{op}") if torchvision.extension._has_ops() '
            "else (lambda f: f))  # patched by falldata scripts/check_lerobot.py\n")


def patch_torchvision() -> None:
    """PyPI's Linux torchvision wheels are CUDA builds: their compiled ops (`_C.so`) link
    against libtorch_cuda and do not load beside the CPU torch this check installs.
    torchvision tolerates that (`extension._has_ops()` turns False, the Python side works;
    LeRobotDataset needs only its transforms) except for two fake-kernel registrations of
    the ops `nms` and `qnms` that it makes unconditionally, so `import torchvision` raises
    "operator torchvision::nms does not exist". The patch guards those two as torchvision
    guards the others. It is applied only when `_C.so` does not load, and fails loudly
    if the file does not have the expected lines (another torchvision version)."""
    spec = importlib.util.find_spec("torchvision")      # locates it without importing it
    if spec is None or not spec.submodule_search_locations:
        sys.exit("FAIL: torchvision is not installed in this venv")
    pkg = Path(next(iter(spec.submodule_search_locations)))
    target = pkg / "_meta_registrations.py"
    text = target.read_text()
    if "patched by falldata scripts/check_lerobot.py" in text:
        print(f"torchvision: {target} already patched")
        return
    probe = subprocess.run([sys.executable, "-c", "import sys, torch; torch.ops.load_library(sys.argv[1])",
                            str(pkg / "_C.so")], capture_output=True, text=True)
    if probe.returncode == 0:
        print("torchvision: compiled ops load beside this torch, no patch needed")
        return
    for line in _UNGUARDED:
        if text.count(line) != 1:
            sys.exit(f"FAIL: {target} does not contain {line.strip()!r} exactly once; "
                     "the patch was written for torchvision 0.28.0")
    for op, line in zip(("nms", "qnms"), _UNGUARDED):
        text = text.replace(line, _GUARDED.format(op=op))
    target.write_text(text)
    print(f"torchvision: its compiled ops do not load beside this CPU torch; guarded the "
          f"nms/qnms fake-kernel registrations in {target}")


class Failure(Exception):
    pass


def check(cond: bool, what: str) -> None:
    if not cond:
        raise Failure(what)


def read(root: Path, episodes: int) -> str:
    os.environ["HF_HUB_OFFLINE"] = "1"       # a local directory: never reach the Hub
    import numpy as np
    import pyarrow.parquet as pq
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    version = importlib.metadata.version("lerobot")
    info = json.loads((root / "meta/info.json").read_text())
    frames = pq.read_table(sorted((root / "data").rglob("*.parquet"))).sort_by("index")
    lengths = pq.read_table(sorted((root / "meta/episodes").rglob("*.parquet"))).sort_by(
        "episode_index").column("length").to_pylist()
    total = info["total_frames"]

    ds = LeRobotDataset(repo_id="local/falldata", root=root)
    check(ds.meta.info["codebase_version"] == "v3.0", f"codebase_version {ds.meta.info['codebase_version']}")
    check(ds.num_episodes == episodes == info["total_episodes"],
          f"episodes: LeRobot {ds.num_episodes}, info.json {info['total_episodes']}, generated {episodes}")
    check(ds.num_frames == len(ds) == total == frames.num_rows,
          f"frames: LeRobot {ds.num_frames}/{len(ds)}, info.json {total}, parquet {frames.num_rows}")
    check(ds.fps == info["fps"], f"fps {ds.fps} vs {info['fps']}")
    check(list(ds.meta.episodes["length"]) == lengths, "episode lengths differ from meta/episodes")
    stats = json.loads((root / "meta/stats.json").read_text())
    check(np.allclose(ds.meta.stats["observation.state"]["mean"], stats["observation.state"]["mean"]),
          "observation.state mean differs from meta/stats.json")
    # float64 as stored (LeRobot's torch transform hands it out as float32, its own choice).
    check(ds.hf_dataset.features["physics_state"].feature.dtype == "float64", "physics_state is not float64")

    seen = [int(item["index"]) for item in ds]
    check(seen == list(range(total)), "iterating the dataset did not yield every frame in order")

    # A frame of the last episode (last shard): every feature's shape, values as in Parquet.
    k = total - lengths[-1] + 5
    item = ds[k]
    check((int(item["episode_index"]), int(item["frame_index"])) == (episodes - 1, 5), f"frame {k} misplaced")
    tasks = pq.read_table(root / "meta/tasks.parquet")
    task = tasks.column("task")[tasks.column("task_index").to_pylist().index(int(item["task_index"]))].as_py()
    check(item["task"] == task, f"task {item['task']!r}, meta/tasks.parquet says {task!r}")
    for name, feature in info["features"].items():
        check(name in item, f"feature {name} missing from a LeRobot item")
        shape = () if feature["shape"] == [1] else tuple(feature["shape"])  # shape [1]: scalars
        check(tuple(item[name].shape) == shape, f"{name}: shape {tuple(item[name].shape)}, expected {shape}")
        stored = np.asarray(frames.column(name)[k].as_py())
        check(np.allclose(item[name].numpy().astype(np.float64), stored.astype(np.float64).reshape(shape)),
              f"{name}: values differ from the Parquet row")
    return (f"PASS: lerobot {version} LeRobotDataset read {root}: {ds.num_episodes} episodes, "
            f"{ds.num_frames} frames at {ds.fps} fps, {len(info['features'])} features with their shapes")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    sub.add_parser("patch-torchvision")
    r = sub.add_parser("read")
    r.add_argument("root", type=Path)
    r.add_argument("--episodes", type=int, required=True)
    args = parser.parse_args()
    if args.cmd == "patch-torchvision":
        patch_torchvision()
        return
    try:
        print(read(args.root, args.episodes))
    except Failure as e:
        sys.exit(f"FAIL: lerobot's LeRobotDataset on {args.root}: {e}")


if __name__ == "__main__":
    main()
