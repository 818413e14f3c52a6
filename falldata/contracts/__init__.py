"""The ONNX interfaces every stage shares, one implementation each.

- `walking`: the nominal walking policy (holosoma G1 ONNX): observation layout, gait
  phase, PD gains, training noise, the 50 Hz control period;
- `predictor`: the streaming fall predictor (RUN_DIR/predictor.onnx), one step per call;
- `protective`: the protective policy's observation frame and history;
- `attitude`: roll/pitch and projected gravity of the pelvis quaternion (used by all three);
- `onnx`: the one onnxruntime session setup.
"""
