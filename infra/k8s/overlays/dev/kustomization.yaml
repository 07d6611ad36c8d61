# Dev: a small cluster (one GPU node, a couple of CPU nodes or a single workstation running kind/k3s).
# Everything scales from zero; jobs use the debug/small presets and short deadlines.
#   kubectl apply -k infra/k8s/overlays/dev
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: mobilewam-dev
labels:
  - pairs:
      mobilewam.dev/env: dev
resources:
  - ../../base
patches:
  - path: pvc.yaml
    target: {kind: PersistentVolumeClaim, name: mobilewam-shared}
  - path: raycluster-size.yaml
    target: {kind: RayCluster}
  - path: rayjob-size.yaml
    target: {kind: RayJob}
  - path: job-gen-sim.yaml
    target: {kind: RayJob, name: mobilewam-gen-sim}
  - path: job-convert-bags.yaml
    target: {kind: RayJob, name: mobilewam-convert-bags}
  - path: job-train.yaml
    target: {kind: RayJob, name: mobilewam-train}
  - path: job-evaluate.yaml
    target: {kind: RayJob, name: mobilewam-evaluate}
  - path: job-eval-sweep.yaml
    target: {kind: RayJob, name: mobilewam-eval-sweep}
