"""Proposal models (constant velocity, lane graph, learned, user plug-ins).

Build one by name with :func:`build_proposal` (``"constant_velocity"``, ``"lane_graph"``,
``"learned"`` or ``"package.module:ClassName"``).
"""

from mps_opt.proposals.base import ProposalModel, ProposalSet
from mps_opt.proposals.registry import available_proposals, build_proposal

__all__ = ["ProposalModel", "ProposalSet", "available_proposals", "build_proposal"]
