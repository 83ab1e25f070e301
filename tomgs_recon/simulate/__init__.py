"""tomgs_recon.simulate: synthetic raw thermal sequences with ground truth (poses, depth, prior).

``simulate_sequence(SimConfig) -> SimSequence`` renders a 3-D scene (room, corridor, office) along
a smooth or aggressive camera path through a microbolometer sensor model. Pure arrays; the stage
``tomgs_recon.stages.simulate`` writes the sequence folder.
"""
from tomgs_recon.simulate.scene import SCENES
from tomgs_recon.simulate.sensor import PriorConfig, SensorConfig
from tomgs_recon.simulate.sequence import SimConfig, SimSequence, simulate_sequence
from tomgs_recon.simulate.trajectory import MOTIONS

__all__ = ["SimConfig", "SimSequence", "simulate_sequence", "SensorConfig", "PriorConfig", "SCENES", "MOTIONS"]
