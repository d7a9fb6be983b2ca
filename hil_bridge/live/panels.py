"""The page's default panels, per plant (by its registry name): a title and the series it draws,
each ``ROLE.COLUMN`` of a node's record row. A series a run does not have is left out."""

from __future__ import annotations

from typing import Any

_QUAD_AXES = ("x", "y", "z")

PANELS: dict[str, list[dict[str, Any]]] = {
    "quadrotor": [
        {"title": "position against reference (m)",
         "series": [f"plant.{a}" for a in _QUAD_AXES] + [f"controller.{a}_ref" for a in _QUAD_AXES]},
        {"title": "truth against the controller's view (m, rad)",
         "series": ["plant.x", "controller.x", "plant.phi", "controller.phi"]},
        {"title": "attitude (rad)",
         "series": ["plant.phi", "plant.theta", "plant.psi", "controller.psi_ref"]},
        {"title": "rotor speeds (rad/s)", "series": ["plant.w1", "plant.w2", "plant.w3", "plant.w4"]},
        {"title": "commands (N, N m)", "series": ["controller.U1", "controller.U2", "controller.U3",
                                                  "controller.U4"]},
        {"title": "top view: path against reference (m)", "kind": "xy",
         "series": ["plant.x", "plant.y", "controller.x_ref", "controller.y_ref"]},
    ],
    "sapf": [
        {"title": "source voltage v_s (V)", "series": ["plant.v_s"]},
        {"title": "currents i_s, i_L (A)", "series": ["plant.i_s", "plant.i_L"]},
        {"title": "DC bus Vc (V)", "series": ["plant.Vc", "controller.Vc"]},
        {"title": "command", "series": ["controller.u"]},
    ],
}
"""Panels by plant; any other plant gets :data:`GENERIC`."""

GENERIC: list[dict[str, Any]] = [
    {"title": "plant state", "series": ["plant.*state"]},
    {"title": "commands", "series": ["controller.*outputs"]},
]
"""``ROLE.*GROUP``: every column of that record group."""


def panels_for(plant: str) -> list[dict[str, Any]]:
    return PANELS.get(plant, GENERIC)
