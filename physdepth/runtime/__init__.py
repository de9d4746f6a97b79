"""Running a trained model: PyTorch, ONNX Runtime and OpenVINO predictors behind one interface."""
