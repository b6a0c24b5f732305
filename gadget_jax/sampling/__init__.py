"""Sampling trajectories: the reverse diffusion process with classifier-free guidance (`reverse`), the
CBF safety term (`cbf`), and the one-call device planner (`device_plan`).

Import from the modules (or `import gadget_jax as gj`); this package re-exports nothing.
"""
