r"""The paper's guarantee: field constants (Assumption 1), the LMI (eq. LMI), Theorem 1's bound.

Notation follows the paper. The stacked error :math:`\chi = [\delta_1; \delta_2; z]` obeys
eq. (ChiDot) with :math:`A = \mathrm{diag}(-K_1, -K_2, K_0 \nabla^2 f(x^*))`,
:math:`B = [0; 0; I_2]`, :math:`C_1 = [0, 0, I_2]`; Lemma 2 bounds the uncertainties with
:math:`\alpha_1 = 2 G_H k_0` and
:math:`\alpha_2^* \le \tfrac{k_0 M_H}{2} \|R^{*-1}\| (\|r_1^*\|^2 + \|r_2^*\|^2)`; if eq. (LMI)
holds for some :math:`\lambda > 0`, Theorem 1 (eq. thMain) gives

.. math::

    \limsup_{t\to\infty} \|x_0(t) - x^*\| \le \alpha_2^* \sqrt{\frac{\gamma_1}{\lambda\, \sigma_{min}(P)}} .

One module per step, each importing only the ones before it; this module gathers their public
functions and types so that ``from common.theory import X`` reaches any of them (the tuning
constants stay in their modules: patch them there):

- :mod:`common.field_constants` -- :math:`M_H`, :math:`L_H`, :math:`G_H` over the plane or a disc;
- :mod:`common.lmi` -- eq. (LMI) solved with cvxpy + Clarabel, every certificate re-checked with numpy;
- :mod:`common.bound` -- Theorem 1's bound, or why there is none (``triseek bound``, :func:`bound_of`);
- :mod:`common.delay_bound` -- the bound with delayed information (docs/delay-bound.md).
"""

from __future__ import annotations

from common.bound import alpha2_star_bound, bound_of, bound_report
from common.delay_bound import delay_bound, delay_margin
from common.field_constants import FieldConstants, field_constants
from common.lmi import LmiResult, LmiSolver, lmi_matrix, system_matrices

__all__ = ["FieldConstants", "LmiResult", "LmiSolver", "alpha2_star_bound", "bound_of", "bound_report", "delay_bound",
           "delay_margin", "field_constants", "lmi_matrix", "system_matrices"]
