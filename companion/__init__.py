"""companion: calibrate a vessel's magnetic compass while it goes about its business.

Frames and units, fixed once for the whole package:
- body frame FRD (x forward, y starboard, z down); earth frame NED;
- angles in radians inside the maths, degrees at the edges (names end in ``_deg``);
- magnetic field in milligauss (``_mG``; 1 mG = 100 nT), time in seconds (``_s``).
- Poisson model (vessel paper (1), (5)): ``raw = (I + F) @ B_body + M``.
"""

__version__ = "0.1.0"

import os as _os

# numpy's OpenBLAS would start a thread per core for every small product (our matrices are
# (10, N) at most) and spin them, fighting the compasses' own threads (pipeline.per_compass)
# for the same cores: a one-hour replay took 1.4 s to calibrate with it, 1.05 s without.
# Before numpy is first imported; a user's own setting stands.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
