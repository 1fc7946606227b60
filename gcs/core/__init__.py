"""The coverage core: pure functions on numpy arrays, no I/O, no clock, no mission file, no MAVLink, no zenoh.

By concept, each compiled loop beside the API it serves:
    sensing      the camera model, f of eq. (2), the field-of-view radius
    grid         the mission space Q as cells, the density phi (eq. 26)
    coverage     H = H_C - H_O (eqs. 5-7), eq. (13) per agent and for a whole team, conic-Voronoi adjacency
    neighbours   the power diagram, G = G_F ∩ G_P, the regular triangles
    barrier      h_ijk (eq. 24) and its gradient, the radical centre (eqs. 22-23, corrected C_ij), the
                 triangle's shared barrier B_T the controller enforces
    qp           the filter QP (eq. 21) on OSQP, refined exactly and checked
    holes        holes after Definition 1
    controller   one agent's perceive / decide, and its configuration
    team         a whole team's controllers stepped together in one process
It imports only numpy, scipy, numba (llvmlite for one bit cast), osqp and itself (an import-linter
contract in pyproject.toml).
"""
