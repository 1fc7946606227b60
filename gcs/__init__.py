"""Coverage supervisor: the coverage core, barriers, QP, offline simulator, logs and vehicle links.

The Python API for notebooks and sweeps:

    from gcs import load_mission, simulate, evaluate, read_log
    m = load_mission("missions/paper.toml")          # or a dict of the same shape
    run = simulate(m, cbf=False, duration=20)        # a MissionLog: run.H, run.states, run.holes, ...
    ev = evaluate(m, run.states[-1])                 # H, gradients, holes, barriers of any states
"""

from gcs.evaluate import Evaluation, evaluate
from gcs.log import MissionLog, read_log
from gcs.mission import Mission, MissionError, load_mission
from gcs.simulate import simulate

__version__ = "0.1.0"
__all__ = ["Evaluation", "Mission", "MissionError", "MissionLog", "evaluate", "load_mission", "read_log",
           "simulate"]
