"""The arms: `Robot` (MJCF, collision spheres, limits), forward kinematics (`arm`) and IK (`ik`).

Import from the modules (or `import gadget_jax as gj`); this package re-exports nothing.
"""
