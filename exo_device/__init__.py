"""The device side of SMAT: what runs on the exoskeleton's computer (a Raspberry Pi) beside ``deploy_exo.py``.

NumPy, python-can and tyro only (``requirements-device.txt``); nothing here imports torch, MuJoCo or the training
side (``smat_env``, ``smat``). ``contract`` is the NumPy policy contract the training side shares with the device.
This file imports nothing, so ``import exo_device.contract`` loads only that module.
"""
