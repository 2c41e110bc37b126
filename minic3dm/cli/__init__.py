"""The command-line programs beyond the demo: train, evaluate, reconstruct.

| command | module | does |
|---|---|---|
| ``python -m minic3dm.train`` (under ``torchrun`` too) | ``train`` | fits the teacher, trains C3DM into a run folder, resumes it |
| ``python -m minic3dm.evaluate RUN`` | ``evaluate`` | the held-out metrics of a run's checkpoint |
| ``python -m minic3dm.reconstruct RUN IMAGES --masks MASKS`` | ``reconstruct`` | depth, canonical maps and point clouds of new images |

``runs`` holds the layout of a run folder, which the three share. The entry points named in
the first column hand over to ``main`` here: ``minic3dm/train/__main__.py``,
``minic3dm/evaluate/__main__.py`` and ``minic3dm/reconstruct.py`` only forward (the package
``minic3dm.train`` itself is the library's training loop, which ``cli.train`` imports).
"""
