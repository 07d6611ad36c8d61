# Base: a shared volume, a long-lived RayCluster, and one RayJob per job. Overlays (../overlays/dev, prod)
# size it. Render: `kubectl kustomize infra/k8s/overlays/dev`; check: `python infra/check_manifests.py`.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: mobilewam
resources:
  - pvc.yaml
  - raycluster.yaml
  - rayjob-gen-sim.yaml
  - rayjob-convert-bags.yaml
  - rayjob-train.yaml
  - rayjob-evaluate.yaml
  - rayjob-eval-sweep.yaml
