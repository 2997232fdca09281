"""PyTorch reference of O3N-tiny (../../../shared/SPEC.md): one module per block of the SPEC table."""
