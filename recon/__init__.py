"""Sparse-view reconstruction: scene graphs, pairwise pointmaps, global alignment with fixed
intrinsics, Procrustes, COLMAP interop, metrics, normals, BiNI and meshes."""
