"""The ONNX contract and the Detection record: KITTI files, detection files, decoding the network."""
