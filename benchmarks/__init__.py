"""Speed and size figures, measured as ratios against a baseline in the same run (``make bench``)."""
