"""What every recipe shares: the stages, the `Task` protocol, configuration, runs and the CLI."""
