"""Pure GPS/INS fusion: samples with timestamps in, estimates with covariances out.

No I/O, no clocks, no globals. Frames: body FRD (x forward, y right, z down), navigation
NED (north, east, down) about a local origin. Quaternions are Hamilton, scalar first
[w, x, y, z], and rotate body vectors into NED: v_ned = q (x) v_body (x) q*.
"""
