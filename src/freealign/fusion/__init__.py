"""The collaborative system around the pose: what is done with ``T_ego_from_collab``.

* :mod:`freealign.fusion.late`: late fusion of boxes (BEV NMS, weighted fusion, latency);
* :mod:`freealign.fusion.warping`: a collaborator's BEV feature map warped into the ego's grid;
* :mod:`freealign.fusion.pose_tracker`: a per-link pose carried between alignments;
* :mod:`freealign.fusion.links`: a :class:`~freealign.temporal.link.LinkTracker` per link, fed
  the motions from both agents' odometry poses;
* :mod:`freealign.fusion.systems`: whole systems (true pose, GNSS, FreeAlign, CoAlign-style)
  run side by side on simulated frames.
"""
