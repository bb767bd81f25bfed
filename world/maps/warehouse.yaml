image: warehouse.png
resolution: 0.1
origin:
- -30.0
- -20.0
- 0.0
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
