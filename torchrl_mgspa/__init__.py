"""torchrl_mgspa: robust multi-agent RL under adversarial state uncertainty, for TorchRL.

Implements He et al., "Robust Multi-Agent Reinforcement Learning with State Uncertainty" (TMLR 2023):
Markov games with state-perturbation adversaries (MG-SPA), tabular RMAQ, and RMAAC beside the MADDPG
and M3DDPG baselines, as TorchRL transforms, modules and loss modules.

Naming: a *state adversary* is the paper's perturbation adversary ĩ attached to agent i. It is never
one of MPE's own "adversary" agents (predators, the deceiving team): every MPE agent, of any team, gets
its own state adversary.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
