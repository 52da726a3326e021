"""Multi-agent task environments on top of ``sim``: the env interface, observation layouts,
task families and the registry of built-in ids."""
