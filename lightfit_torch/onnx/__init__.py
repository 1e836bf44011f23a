"""The ONNX models of lightfit's stages, and their parity checks in onnxruntime (export/README.md).

One module per job; each imports only from those above it (``common`` <- ``shading``,
``polish``, ``probe``, ``estimator`` <- ``fit`` <- ``check``):

- ``common``: what every model shares: file names, opsets, the exporter and its fixes, the
  descriptions' header, sessions, input and output checks, random test inputs and problems.
- ``shading``: shading.onnx, the shading model (``model.shade``).
- ``polish``: refine.onnx, the full-parameter polish (``fit.refine_lights``).
- ``probe``: probe.onnx, the probe step (``ibl``): its traced module, export, load, run, parity.
- ``estimator``: the traced estimator of fit.onnx (starts, search, judge).
- ``fit``: fit.onnx: export, loading, running, parity and quality.
- ``check``: all four models at once: ``export_models`` and ``check_models`` (``lightfit
  export-onnx``, ``lightfit check-onnx``).
"""
