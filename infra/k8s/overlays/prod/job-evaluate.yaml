# The paper's protocol on MS-HAB SetTable (assets on the shared volume): 3 runs, 512 env actors.
- op: replace
  path: /spec/entrypoint
  value: python -m jobs.evaluate --checkpoint /mnt/shared/runs/mobilewam-full/deploy --output /mnt/shared/eval/mobilewam-full --suite mshab --episodes 100 --runs 3 --workers 512 --mode shared --policy-gpus 1
- {op: replace, path: /metadata/annotations/mobilewam.dev~1workers, value: "512"}
