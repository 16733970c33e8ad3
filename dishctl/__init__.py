"""dishctl: DISH (Ha, Park et al., ICRA 2021) as a staged CLI toolkit."""

__version__ = "0.1.0"
