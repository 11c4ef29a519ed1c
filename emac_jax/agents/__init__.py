"""Agents of EMAC+: the LLM expert (plan, reflect, replan) and its long-term memory P."""
