"""Pure tensor math of the thesis: one function per equation (no TorchRL, no TensorDict)."""
