"""MARL-library interop: the world for TorchRL and BenchMARL (issue 27).

:mod:`ceda.marl.drivers` (NumPy only) turns the batched core into the two action spaces a
library sees; :mod:`ceda.marl.torchrl_env` is the TorchRL ``EnvBase``,
:mod:`ceda.marl.benchmarl_task` the BenchMARL task, :mod:`ceda.marl.policy` a trained
library policy as a :class:`~ceda.policies.base.Policy`. The last three need the
optional extra: ``pip install -e ".[marl]"``.
"""
