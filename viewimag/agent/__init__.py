"""DreamerV1 with a multi-view encoder: world model (``world_model``, ``rssm``), behaviour learning
in imagination (``actor_critic``), and the agent that ties them together (``dreamer``)."""
