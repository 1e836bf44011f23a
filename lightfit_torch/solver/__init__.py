"""Step 2 of the method: the fit of ambient + N lights to probe radiances (METHOD.md, section 4).

- ``driver``: the one Levenberg-Marquardt driver (state per problem, step decision, stopping).
- ``varpro``: the variable-projection problem (directions and shapes; the ambient and
  radiances solved linearly, non-negative), derivatives by ``torch.func``.
- ``full``: the full 3 + 5N problem of the polish (``fit.refine_lights``, refine.onnx).
- ``starts``: start directions from the targets (matching pursuit) and the linear solves
  that seed them.
- ``search``: screening, narrowing and refinement of the starts, in blocks.
- ``backends``: who runs the driver: ``torch`` (the definition) or ``native`` (the compiled
  accelerator of the same algorithm, ``lightfit_torch.native``).
- ``linalg``: small batched linear algebra (Cholesky factors and solves, unrolled for ONNX).

The public entry points are ``lightfit_torch.fit.fit_lights`` and ``refine_lights``.
"""
