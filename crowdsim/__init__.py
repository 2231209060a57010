"""crowdsim package."""
