"""What happens around an endpoint: admission control (bounded compute and queues), API keys and
path confinement, the metrics middleware and registry, JSON error answers, ASGI helpers."""
