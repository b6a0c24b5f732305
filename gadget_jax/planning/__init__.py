"""Planning: `plan` (`plan`) as a pipeline of named stages (`stages`) over a validated query (`query`)
and its result (`result`); the recovery stages (`recovery`), OMPL planners (`ompl`) and problem
sampling (`problems`).

Import from the modules (or `import gadget_jax as gj`); this package re-exports nothing.
"""
