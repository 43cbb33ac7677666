"""What a trained network is run with: DepthPredictor (a checkpoint or an ONNX file at an image's own
size), the ONNX export, int8 quantisation and the CPU it is made for."""
