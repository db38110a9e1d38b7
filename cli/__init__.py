"""The typer app (installed as ``crdagger.cli``). Each command parses its options, builds a
config and calls one library function; heavy imports stay inside command bodies so that
``crdagger --help`` does not import torch, mujoco or mlflow."""
