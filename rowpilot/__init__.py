"""rowpilot: open auto-steering and navigation for farm vehicles.

One import namespace; the source folders of the checkout are mapped into it by
the build (pyproject.toml ``[tool.setuptools] package-dir``):

========================  ==============  ==============================================
import name               folder          layer
========================  ==============  ==============================================
``rowpilot.protocol``     ``protocol/``   pure codecs, key space, messages, safety limits
``rowpilot.services``     ``services/``   the vehicle services (pure cores + thin shells)
``rowpilot.bridge``       ``bridge/``     Zenoh to the steering hardware (CAN, RS232)
``rowpilot.sim``          ``sim/``        plants, device emulators, the lockstep simulator
``rowpilot.bench``        ``rowpilot/``   benchmarks
``rowpilot.demo``         ``rowpilot/``   the simulated mission
``rowpilot.cli``          ``rowpilot/``   the ``rowpilot`` command (``commands``: its table)
========================  ==============  ==============================================

The layers (which part may import which) are import-linter contracts in
pyproject.toml ``[tool.importlinter]``, checked by ``./run lint``. What each part
needs installed: the vehicle services the base dependencies only; the simulator
the ``sim`` extra; monitor, record, replay, report and calibrate the ``tools``
extra; bench and demo both (``pip install "rowpilot[sim,tools]"``).
"""
