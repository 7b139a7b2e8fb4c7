"""The vision sensor's stages: one module per step of the two papers.

Seed 000 (Jordán et al.): ``line_geometry`` (section IV, steps A–K), ``line_rate``
(section V), ``supervisor`` (section VI). Seed 001 (Caccia): ``laser_triangulation``
(section 4, eqs. 1–8), ``interest_areas`` (section 5, eqs. 9–10, with ``correlation`` and
``tracking_image``), ``token_motion`` (section 6, eqs. 11–17). Shared: ``camera`` (the
pinhole model and the laser rays) and ``pyramid`` (the frame's area averages).
"""
