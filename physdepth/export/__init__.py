"""Writing a trained model to one ONNX file (fp32, or int8 quantized), checked against PyTorch."""
