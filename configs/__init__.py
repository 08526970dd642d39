"""The built-in configurations: one YAML file each, installed as ``ctgym.configs`` package data."""
