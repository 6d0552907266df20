"""The names of the choices the options take, apart from :mod:`deftransfer.options` so that the command
line can list them without loading numpy (see :mod:`deftransfer.options` for what each means)."""

#: ``"gradient"``: vertices only (Botsch et al. 2006), the default (it is the faster one);
#: ``"paper"``: vertices and the target's fourth vertices as unknowns (Sumner & Popović 2004, eq. 8).
FORMULATIONS = ("gradient", "paper")
#: ``"uniform"``: every matched pair weighs the same (the paper's energy, eq. 9);
#: ``"area"``: each pair weighted by its target triangle's area (the usual Poisson form).
WEIGHTINGS = ("uniform", "area")
#: What unmatched target triangles do: ``"auto"`` (small gaps take their neighbours' deformation,
#: large regions stay at rest), ``"fill"`` (all take their neighbours'), ``"identity"`` (all stay at
#: rest), ``"none"`` (they get no term: a target vertex on no matched triangle is then an error).
UNMATCHED = ("auto", "fill", "identity", "none")
#: The sparse Cholesky backends (:mod:`deftransfer.linalg`).
BACKENDS = ("cholmod", "cholespy", "igl", "scipy")
#: Mesh formats of folder outputs.
MESH_FORMATS = ("obj", "ply", "off")
#: ``unmatched="auto"``: an unmatched set deeper than this times √(target area) is a region.
REGION_DEPTH = 0.05
