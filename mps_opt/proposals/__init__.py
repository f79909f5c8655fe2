"""Proposal models (constant velocity, lane graph, learned, user plug-ins)."""

from mps_opt.proposals.base import ProposalModel, ProposalSet

__all__ = ["ProposalModel", "ProposalSet"]
