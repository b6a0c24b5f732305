"""Planning: `plan` (`plan`), recovery stages (`recovery`), OMPL planners (`ompl`) and problem
sampling (`problems`).

Import from the modules (or `import gadget_jax as gj`); this package re-exports nothing.
"""
