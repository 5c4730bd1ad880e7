"""Sim-to-real gap diagnosis: where the gap lies, which unmodelled effect causes it,
how far it shrinks once that effect is added; checked on logs whose effect is withheld.

Modules: `data` (log -> regular grid, outlier/stale rejection, data-derived start states),
`model` (batched k-step prediction with any catalogue effect), `fit` (nominal + effect
parameters by least squares with a batched Jacobian), `core` (the diagnosis: where / which /
how far, pure), `report` (table, HTML/PNG atlas and overlays), `synth` (withheld-effect logs),
`bench` (`rover-gcs bench diagnose`), `cli` (`rover-gcs diagnose`; a raw DART CSV is read by
`gcs.importers.dart_pose_log`), `bench_dart` and `dart_reference` (`rover-gcs bench dart`).
"""
