"""Seeded synthetic blocks with ground truth (Maltese cross, forward-moving rig, generic rigs, a
convergent self-calibration network)."""

from colmap_rig.simulate.block import SimulatedBlock, truth_dict, write_block
from colmap_rig.simulate.convergent import convergent_network, dslr_camera
from colmap_rig.simulate.forward_rig import forward_rig_block, simulate_forward_rig
from colmap_rig.simulate.generic import SIZES, generic_block, generic_size, simulate_generic
from colmap_rig.simulate.maltese import maltese_block, simulate_maltese

__all__ = ["SIZES", "SimulatedBlock", "convergent_network", "dslr_camera", "forward_rig_block", "generic_block", "generic_size", "maltese_block",
           "simulate_forward_rig", "simulate_generic", "simulate_maltese", "truth_dict", "write_block"]
