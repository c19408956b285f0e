"""The auxiliary law's Lipschitz constants on the paper's cart (docs/guarantees.md, section 5).

(30) bounds the deviation after the horizon with L = ||A_K||, A_K = A_d - B_d K the closed
loop of the LQR gain at the MPC period. This prints L in the Euclidean norm and in the P-norm
the robust design uses (P the DARE solution), with what each makes of the sum of L^j.
"""

import numpy as np
import scipy.linalg

from mpcism_mj import run

stack, _, metrics = run("cart_event_triggered", ["sim.duration=0.2"])
A_d, B_d = stack.nominal.discretize(stack.config.rates.mpc_period)[:2]
K, P = np.array(metrics["K"]), np.array(metrics["P"])
A_K = A_d - B_d @ K
root = scipy.linalg.sqrtm(P).real
L_2 = np.linalg.norm(A_K, 2)
L_P = np.linalg.norm(root @ A_K @ np.linalg.inv(root), 2)
eig = np.linalg.eigvalsh(P)
print(f"spectral radius of A_K: {max(abs(np.linalg.eigvals(A_K))):.3f}")
print(f"||A_K||_2 = {L_2:.4f}: sum of L^j -> {1 / (1 - L_2):.0f}")
print(
    f"||A_K||_P = {L_P:.3f}: sum of L^j -> {1 / (1 - L_P):.1f}, "
    f"change of norm sqrt(l_max / l_min) = {np.sqrt(eig.max() / eig.min()):.2f}"
)
