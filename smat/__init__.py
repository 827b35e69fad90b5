"""The training side of SMAT: what the stage scripts (through ``smat_env``), ``evaluate.py`` and the benchmarks
build on. ``train``, ``spec``, ``nets``, ``warp_backend`` and ``export`` serve training and the export;
``gait_analysis``, ``rollouts``, ``sim_report``, ``effect``, ``trial``, ``dataset``, ``video``,
``learning_curves`` and ``report`` are ``evaluate.py``'s jobs (docs/architecture.md). This file imports nothing,
so ``import smat.spec`` loads only that module; the device side is the ``exo_device`` package."""
