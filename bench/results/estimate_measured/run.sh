# The table of docs/results.md §5 (measured estimate) from the committed run records (a second):
.venv/bin/python bench/estimate_error.py \
  --measured "heldout2 robot, 12 views (quick), fixed and active=bench/results/estimate_measured/val_robot" \
  --measured "heldout2, 20 views (standard), fixed=bench/results/estimate_measured/val_h2" \
  --measured "specular vase and gear, 12 views, fixed=bench/results/estimate_measured/val_spec" \
  --measured "specular vase and gear, 12 views, two phases=bench/results/estimate_measured/val_spec_two" \
  --measured "development, hemisphere, 12 views, fixed=bench/results/estimate_measured/val_hemi" \
  --measured "development, 8 views, fixed=bench/results/estimate_measured/val_dev8" \
  --measured "development, 40 views, fixed=bench/results/estimate_measured/val_dev40" \
  --json bench/results/estimate_measured/estimate_error_measured.json
