"""The one onnxruntime session setup: CPU, one thread, a one-line error for a bad file.

Every ONNX interface (walking policy, predictor, protective policy) is run through
`onnx_session`, so thread counts and error handling cannot drift apart between callers.
One intra- and one inter-op thread: the models are small (a step takes tens of
microseconds), and parallelism comes from worker processes, not from inside one call.
"""

from __future__ import annotations

from pathlib import Path

from falldata.errors import FalldataError


def onnx_session(model: Path | str | bytes, what: str, threads: int = 1):
    """An `onnxruntime.InferenceSession` on CPU for `model` (a path or serialized bytes).

    `what` names the model in the error ("policy x.onnx", "predictor run y") when it does
    not load.
    """
    try:
        import onnxruntime as ort
    except ImportError:
        raise FalldataError(f"{what} needs onnxruntime (pip install onnxruntime)") from None
    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = threads
    source = model if isinstance(model, bytes) else str(model)
    try:
        return ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        raise FalldataError(f"{what} is not a valid ONNX model: {str(exc).splitlines()[0]}") from None


def session_metadata(session) -> dict[str, str]:
    """The model's custom metadata (key -> string value)."""
    return dict(session.get_modelmeta().custom_metadata_map)
