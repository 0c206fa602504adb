"""Running stages over a manifest: the pipeline config, the runner, executors, preflight,
progress, the console and the cache tools."""
