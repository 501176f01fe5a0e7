"""Drivers of the engine's worlds: the agent protocol (``base``) and the privileged route
follower. The oracle agent lives with the simulator-scored values it selects by
(``mpa.counterfactual.oracle``); agents are built by name through ``mpa.registry``."""
