"""FastFlowGS: streaming 4D Gaussian Splatting for large-displacement multi-view video."""
