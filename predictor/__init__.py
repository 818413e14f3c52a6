"""The fall predictor: features, sequences, GRU/MLP models, training, evaluation, ONNX export."""
