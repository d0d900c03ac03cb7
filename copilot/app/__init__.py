"""The composition root: a session built from a configuration, its recording, its run and figures.

Only this package, the ``cli.py`` files and ``tui/`` join the layers: they build the devices a
configuration names through :mod:`copilot.registry`, wire the recorder and the cameras to the
controller's bus, and report what a run measured. The core below (``copilot/`` outside ``app/``)
imports none of ``drivers/``, ``sim/``, ``policy/`` or ``tui/``; see ``docs/architecture.md``.

- :mod:`copilot.app.session`: :func:`build_session`, the models, devices, policy and controller.
- :mod:`copilot.app.recording`: :class:`SessionRecording`, the recorder and its cameras.
- :mod:`copilot.app.stats`: :func:`run_stats`, the figures a run reports about itself.
- :mod:`copilot.app.commands`: the operator's line protocol (``copilot run --commands stdin``).
- :mod:`copilot.app.run`: :func:`run_headless`, what ``copilot run`` does.
"""
