"""The compiled kernels (``projected.c``, ``probe.c``, ``sizes.c``, ``shade.c``), compiled on
first use and cached per machine: :mod:`~lightfit_torch.native.build` compiles, caches,
trusts and loads the library, :mod:`~lightfit_torch.native.kernels` holds the bindings,
re-exported here.

``projected.c`` is the driver's step (:mod:`lightfit_torch.solver.driver`) on the
variable-projection problem of :mod:`lightfit_torch.solver.varpro`, for the default light
model, written out for one problem at a time: the same non-negative linear solve, Kaufman's
Gauss-Newton matrix and ``driver.decide`` rule, with the driver's constants
:data:`lightfit_torch.solver.driver.LM` passed in on every call, and a problem's working set
kept in cache instead of passed through hundreds of tensor operations per iteration. The cost
and the linear solve are double precision; the products that only make the gradient and the
Gauss-Newton matrix are single (the head of ``projected.c`` says why). The torch backend
(``torch.func`` derivatives) is the definition; ``tests/test_native.py`` checks the two
against each other, problem by problem.

``probe.c`` is the probe step compiled: the cell moments of float32 pixel blocks in one pass
(``kernels.add_moments``), and the end of the step (cell moments to probe radiance, normal by
normal, an antipode from its pair's sums by one dot product) as loops instead of three sparse
products; ``tests/test_ibl.py`` checks both against the torch operators. It also sums a
panorama's sketch in the same read (``kernels.box_sums``; ``tests/test_split.py`` checks it
against the pooling it stands in for).

``sizes.c`` is the paper's mode's rule for the lights' sizes on that sketch
(``kernels.sketch_sizes``; ``tests/test_split.py`` checks it against the NumPy rule of
``split.sketch_sizes``), and ``shade.c`` the search's judge, the dense squared error of many
refined starts' lights (``kernels.shade_errors``; ``tests/test_native.py`` checks it against
``dense.dense_squared_error``).

Entry points: :func:`run_lm`, :func:`linearize`, :func:`first_lobes`, :func:`greedy_lobes`,
:func:`probe` on a :func:`probe_plan`, :func:`box_sums`, :func:`sketch_sizes`,
:func:`shade_errors` (:mod:`~lightfit_torch.native.kernels` says what each does);
:func:`built` says whether they can run without compiling.

Where no compiler works, or with ``LIGHTFIT_NATIVE=0``, :func:`available` is false,
:func:`unavailable_reason` says why, and ``fit_lights(backend="auto")`` uses the torch backend
(a ``RuntimeWarning`` says so, once per process; ``lightfit fit`` says it in one line).
"""

from lightfit_torch.native.build import available, built, needs_build, unavailable_reason
from lightfit_torch.native.kernels import (
    ProbePlan,
    box_sums,
    first_lobes,
    greedy_lobes,
    linearize,
    probe,
    probe_plan,
    run_lm,
    shade_errors,
    sketch_sizes,
)

__all__ = [
    "available",
    "box_sums",
    "first_lobes",
    "greedy_lobes",
    "linearize",
    "built",
    "needs_build",
    "ProbePlan",
    "probe",
    "probe_plan",
    "run_lm",
    "shade_errors",
    "sketch_sizes",
    "unavailable_reason",
]
