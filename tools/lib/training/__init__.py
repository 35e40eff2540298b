"""Training of the learned controllers for ``tools/train`` (paper section IV): windows and
their split, the FNN/LSTM/GRU modules, the training loop, metrics, ONNX export with metadata,
the Table III ablation, the model card and the loss plot. Needs PyTorch (the ``train`` extra).
"""
