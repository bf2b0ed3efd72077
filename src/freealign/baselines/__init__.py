"""Methods FreeAlign is compared with, each with :func:`freealign.align`'s call shape.

* :mod:`freealign.baselines.classic`: the oracle (true correspondences), ICP, greedy growth;
* :mod:`freealign.baselines.graph_matching`: RRWM, IPFP, SM (``pip install freealign[baselines]``);
* :mod:`freealign.baselines.pcagm`: PCA-GM, trained here from scratch;
* :mod:`freealign.baselines.coalign`: a CoAlign-style pose graph over several agents.
"""
