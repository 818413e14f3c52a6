"""Bad input gives one clear line on stderr, a non-zero exit, and nothing half-written."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper
from typer.testing import CliRunner

from cli.main import app

runner = CliRunner()


def _invoke(*args: str):
    result = runner.invoke(app, [str(a) for a in args])
    return result


def _assert_one_line_error(result, pattern: str) -> None:
    assert result.exit_code != 0, result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ") and pattern in lines[0], lines[0]


def _write_gemm_onnx(path: Path, n_in: int, n_out: int, metadata: dict | None) -> None:
    weight = helper.make_tensor("W", TensorProto.FLOAT, [n_in, n_out], np.zeros(n_in * n_out, np.float32))
    bias = helper.make_tensor("B", TensorProto.FLOAT, [n_out], np.zeros(n_out, np.float32))
    node = helper.make_node("Gemm", ["actor_obs", "W", "B"], ["action"])
    graph = helper.make_graph(
        [node], "policy",
        [helper.make_tensor_value_info("actor_obs", TensorProto.FLOAT, [1, n_in])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, n_out])],
        initializer=[weight, bias],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    for key, value in (metadata or {}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, path)


@pytest.mark.parametrize(
    "args, pattern",
    [
        (["--factors", "4"], "--factors must be in 1..3"),
        (["--factors", "0"], "--factors must be in 1..3"),
        (["--episodes", "-3"], "positive count"),
        (["--episodes", "2", "--falls", "2"], "exactly one of"),
        (["--workers", "-1"], "--workers must be positive"),
        (["--policy", "does-not-exist.onnx"], "policy not found"),
        (["--robot-xml", "missing.xml"], "robot model not found"),
        (["--backend", "gpu"], "--backend must be one of"),
        (["--backend", "warp", "--workers", "2"], "runs in one process"),
    ],
)
def test_bad_options(tmp_path, args, pattern):
    out = tmp_path / "out"
    _assert_one_line_error(_invoke("generate", out, "--episodes", "1", *args) if "--episodes" not in args
                           else _invoke("generate", out, *args), pattern)
    assert not out.exists()


@pytest.mark.unit
def test_malformed_mjcf_and_onnx(tmp_path):
    out = tmp_path / "out"
    bad_xml = tmp_path / "bad.xml"
    bad_xml.write_text("<mujoco><worldbody><body></mujoco>")
    _assert_one_line_error(_invoke("generate", out, "--episodes", "1", "--robot-xml", bad_xml), "not valid MJCF")
    no_g1 = tmp_path / "no_g1.xml"
    no_g1.write_text("<mujoco><worldbody><body name='b'><joint name='j'/><geom size='0.1'/></body></worldbody></mujoco>")
    _assert_one_line_error(_invoke("generate", out, "--episodes", "1", "--robot-xml", no_g1), "no actuated joint")
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not an onnx file")
    _assert_one_line_error(_invoke("generate", out, "--episodes", "1", "--policy", garbage), "not a valid ONNX")
    no_meta = tmp_path / "no_meta.onnx"
    _write_gemm_onnx(no_meta, 100, 29, None)
    _assert_one_line_error(_invoke("generate", out, "--episodes", "1", "--policy", no_meta), "lacks ONNX metadata")
    wrong_size = tmp_path / "wrong_size.onnx"
    _write_gemm_onnx(wrong_size, 90, 29, {"dof_names": '["a"]', "kp": "[1]", "kd": "[1]"})
    _assert_one_line_error(_invoke("generate", out, "--episodes", "1", "--policy", wrong_size), "input of size 100")
    assert not out.exists()


def test_unwritable_and_foreign_directories(tmp_path):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    _assert_one_line_error(_invoke("generate", a_file / "sub", "--episodes", "1"), "not writable")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    _assert_one_line_error(_invoke("generate", foreign, "--episodes", "1"), "not a falldata dataset")
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]


def _mount_tmpfs(path: Path, options: str) -> bool:
    path.mkdir()
    return subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def test_read_only_and_full_output_directory(tmp_path):
    read_only, full = tmp_path / "ro", tmp_path / "full"
    if not _mount_tmpfs(read_only, "ro,size=1m"):
        pytest.skip("cannot mount tmpfs here (needs root)")
    try:
        _assert_one_line_error(_invoke("generate", read_only / "ds", "--episodes", "1"), "not writable")
    finally:
        subprocess.run(["umount", str(read_only)], check=False)
    if not _mount_tmpfs(full, "size=300k"):
        pytest.skip("cannot mount tmpfs here (needs root)")
    try:
        result = _invoke("generate", full / "ds", "--episodes", "2", "--shard-size", "2", "--workers", "1",
                         "--no-progress")
        _assert_one_line_error(result, "cannot write shard 0")
        assert not list((full / "ds").rglob("*.tmp"))          # nothing half-written
        assert not (full / "ds" / "data").exists() or not list((full / "ds" / "data").rglob("*.parquet"))
    finally:
        subprocess.run(["umount", str(full)], check=False)


@pytest.mark.unit
def test_help_explains_units_and_ranges():
    result = _invoke("generate", "--help")
    assert result.exit_code == 0
    for text in ("1..3", "m/s", "ms", "cm"):
        assert text in result.output


def test_demo_runs_the_whole_pipeline(tmp_path):
    result = _invoke("demo", tmp_path / "demo", "--episodes", "12", "--seed", "5", "--workers", "2")
    assert result.exit_code == 0, result.output + result.stderr
    for step in range(1, 9):
        assert f"[{step}/8]" in result.output
    out = tmp_path / "demo"
    assert (out / "report.html").stat().st_size > 10_000
    assert (out / "predictor" / "predictor.onnx").exists()
    assert (out / "init_states" / "eval" / "damage.md").exists()
    assert list((out / "dataset" / "mcap").glob("*.mcap"))
    assert (out / "closed_loop" / "protect_summary.json").exists()


@pytest.mark.unit
def test_generate_summary_of_a_complete_dataset_says_so(capsys):
    from types import SimpleNamespace

    from cli.common import print_summary

    summary = dict(out_dir="ds", episodes=32, falls=12, invalid=0, frames=8000, impact_times_s=[3.0, 3.5],
                   resimulated_episodes=0, episodes_per_s=0.0, elapsed_s=2.1)
    print_summary(SimpleNamespace(**summary, new_episodes=0))
    assert "already complete: nothing simulated (2.1 s)" in capsys.readouterr().out
    print_summary(SimpleNamespace(**{**summary, "episodes_per_s": 9.5}, new_episodes=16))
    assert "throughput 9.50 episodes/s over 2.1 s" in capsys.readouterr().out
