"""Measuring the aligner: metrics, detection AP, the spatial evaluation, attacks, planted truth.

* :mod:`freealign.evaluation.metrics`: pose error, common objects, the spatial summary;
* :mod:`freealign.evaluation.detection`: average precision (OpenCOOD's counting);
* :mod:`freealign.evaluation.spatial`: named methods over pair cases, side by side;
* :mod:`freealign.evaluation.attacks`: adversarial messages and their scoring;
* :mod:`freealign.evaluation.planted`: planted-truth layouts and pairs.
"""
