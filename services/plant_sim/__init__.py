"""The simulated plant behind the gateway contract: `ctm serve plant`."""
