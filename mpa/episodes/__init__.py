"""Closed-loop episodes: an agent driving one scene from one seed, stepped, recorded and scored
(``runner``: ``EpisodeDriver``, ``run_episode``, ``SelectionConfig``)."""
