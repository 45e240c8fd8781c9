"""Types of the compiled reference loop (src/hil/harness/_fastref.c)."""

import numpy as np

class Reference:
    # Reference(dt, couplers, carriages, masses, mass_terms, track_pos, segments,
    #           regions, base_mu, events, laws, x0, v0, v_limit, max_deformation): the
    # nine tables of plant.model.TrainModel.compiled_tables after dt (see _fastref.c)
    def __init__(self, dt: float, *tables_laws_and_state: object) -> None: ...
    def run(self, k0: int, k1: int, arrays: tuple[np.ndarray, ...], d1: np.ndarray | None,
            d2: np.ndarray | None, d4: np.ndarray | None) -> int: ...
    def state(self) -> tuple[list[float], list[float], list[float]]: ...
