"""Reproduction of the paper's experiment in simulation (Figs. 10-14 and the z_c table)."""

from .run import PAPER_MEASURED, run_paper

__all__ = ["run_paper", "PAPER_MEASURED"]
