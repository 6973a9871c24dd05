"""Configs and entry points (`python -m experiments.NAME`)."""
