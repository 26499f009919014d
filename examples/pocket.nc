(hilservo example part: the outline of a 60 x 40 mm pocket with 8 mm corner radii,)
(an island inside it cut the other way round, and a 6 mm radius bore as a full circle)
(units mm, absolute; feed 2 m/min on the contour, 1.2 m/min in the bore; rapids at the rapid feed)
%
N10 G17 G21 G90 G94
N20 G0 X8 Y0
N30 G1 X52 F2000
N40 G3 X60 Y8 I0 J8          (counter-clockwise corners: climb the outline)
N50 G1 Y32
N60 G3 X52 Y40 R8
N70 G1 X8
N80 G3 X0 Y32 I0 J-8
N90 G1 Y8
N100 G3 X8 Y0 R8
N110 G4 P0.1                 (dwell)
N120 G0 X20 Y12
N130 G2 X20 Y28 R8           (clockwise: the island the other way round)
N140 G1 X40
N150 G2 X40 Y12 R8
N160 G1 X20
N170 G91 G0 X10 Y8            (incremental: to the island's centre)
N180 G90 G0 X36 Y20
N190 G2 X36 Y20 I-6 J0 F1200  (a full circle, clockwise)
N200 G0 X0 Y0
N210 M30
