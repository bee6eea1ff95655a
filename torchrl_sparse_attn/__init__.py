"""SparseMAAC as a TorchRL plugin: attention normalizers, the attention critic, the MAAC loss."""
