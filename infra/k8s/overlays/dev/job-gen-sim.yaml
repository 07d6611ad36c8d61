- op: replace
  path: /spec/entrypoint
  value: python -m jobs.gen_sim --output /mnt/shared/datasets/sim-settable --workers 4 --quiet
- {op: replace, path: /spec/activeDeadlineSeconds, value: 14400}
- {op: replace, path: /metadata/annotations/mobilewam.dev~1workers, value: "4"}
