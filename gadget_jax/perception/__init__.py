"""Sensed geometry: occupied voxels (`voxels`), depth cameras (`cameras`), multi-view carving
(`carving`) and the scanned digital twin (`twin`).

Import from the modules (or `import gadget_jax as gj`); this package re-exports nothing.
"""
