"""Long-term voting over the last M predictions (host NumPy / numba code after the jitted network):
`long_term` (memory, voxel voting VBV, instance voting IBV), `dbscan`, `boxes` and their kernels."""
