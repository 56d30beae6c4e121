"""Fig. 3 of the paper: the planar probability field of the next key point.

    PYTHONPATH=. python -m experiments.fig3_field

The key point p_i sits at the origin with its tangent along +x; the marker spacing is
10 mm (as in the paper's figure) and the tracker noise 0.25 mm. The field is
``dlojax.field.log_likelihood`` of a candidate q at ``(rho / spacing, theta)`` in the plane
of the tangent, with the default parameters for this spacing and noise. Eight example
configurations are overlaid: arcs of one spacing leaving p_i along the tangent with
turning angles 2 theta, their end nodes on the constant-curvature locus
``rho*(theta) = spacing sin(theta) / theta``. The table lists the field at each example
end node, at points 10 % short and long of it along the chord, and 10 degrees off it.
Writes experiments/results/fig3_field.md and fig3_field.png.
"""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from dlojax import field as F
from dlojax.spec import DLOSpec
from experiments import _common as C

SPACING = 0.010
THETAS = np.deg2rad([-120, -75, -40, -12, 12, 40, 75, 120])


def field_at(q, params):
    """log p of candidates q (..., 2) in the plane, p_i at 0, tangent +x."""
    q3 = jnp.concatenate([jnp.asarray(q), jnp.zeros(q.shape[:-1] + (1,))], -1)
    rho, theta = F.polar(jnp.zeros(3), jnp.array([1.0, 0.0, 0.0]), q3)
    return np.asarray(F.log_likelihood(rho / SPACING, theta, params))


def end_node(theta, scale=1.0, turn=0.0):
    rho = SPACING * np.sinc(theta / np.pi) * scale
    return np.array([rho * np.cos(theta + turn), rho * np.sin(theta + turn)])


def main():
    params = F.default_params(DLOSpec(2, SPACING))
    rows = ["| θ (deg) | end node (mm) | log p on locus | 10 % short | 10 % long | "
            "10° off |", "|---|---|---|---|---|---|"]
    for th in THETAS:
        pts = np.stack([end_node(th), end_node(th, 0.9), end_node(th, 1.1),
                        end_node(th, 1.0, np.deg2rad(10))])
        lp = field_at(pts, params)
        x, y = pts[0] * 1e3
        rows.append(f"| {np.rad2deg(th):.0f} | ({x:.2f}, {y:.2f}) | {lp[0]:.2f} | "
                    f"{lp[1]:.2f} | {lp[2]:.2f} | {lp[3]:.2f} |")
    sigma = np.asarray(F.covariance(params))
    notes = (f"Spacing {SPACING * 1e3:.0f} mm, noise 0.25 mm; Sigma over (rho/spacing, "
             f"theta) = diag({sigma[0, 0]:.2e}, {sigma[1, 1]:.2e}) (off-diagonal "
             f"{sigma[0, 1]:.1e}).")
    C.write("fig3_field", "Fig. 3: planar probability field of the next key point",
            "\n".join(rows), notes)
    _plot(params)


def _plot(params):
    plt = C.plt()
    n = 401
    ext = 1.3 * SPACING
    xs = np.linspace(-ext, ext, n)
    gx, gy = np.meshgrid(xs, xs)
    lp = field_at(np.stack([gx, gy], -1), params)
    fig, ax = plt.subplots(figsize=(6.2, 5.4))
    im = ax.imshow(np.exp(lp - lp.max()), extent=[-ext * 1e3, ext * 1e3] * 2, origin="lower",
                   cmap="viridis")
    fig.colorbar(im, ax=ax, label="p(q | p_i), relative to its maximum")
    ax.plot([-SPACING * 1e3, 0], [0, 0], color="C1", lw=2.5, label="previous segment")
    for th in THETAS:
        # The arc of one spacing with end tangent turned by 2 theta (curvature 2 theta / L).
        k = 2 * th / SPACING
        s = np.linspace(0, SPACING, 60)
        if abs(k) > 1e-9:
            arc = np.stack([np.sin(k * s) / k, (1 - np.cos(k * s)) / k], -1)
        else:
            arc = np.stack([s, 0 * s], -1)
        ax.plot(*(arc.T * 1e3), "--", color="C2", lw=1.2)
        ax.plot(*(end_node(th) * 1e3), "o", color="C1", ms=6)
    ax.plot(0, 0, "o", color="C1", ms=8, label="nodes")
    ax.plot([], [], "--", color="C2", label="arcs to the example next nodes")
    ax.set_xlabel("x (mm), along the tangent at p_i")
    ax.set_ylabel("y (mm)")
    ax.set_aspect("equal")
    ax.legend(loc="lower left", fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(C.RESULTS, "fig3_field.png"), dpi=120)


if __name__ == "__main__":
    main()
