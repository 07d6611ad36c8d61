# Prod: 8-GPU nodes for training/encoding, 32-core nodes for simulation/conversion/evaluation, a large RWX
# volume. Set `images.newName` to the registry you push infra/docker's image to (keep the tag).
#   kubectl apply -k infra/k8s/overlays/prod
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: mobilewam
labels:
  - pairs:
      mobilewam.dev/env: prod
resources:
  - ../../base
images:
  - name: mobilewam/mobilewam
    newName: registry.example.com/ml/mobilewam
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
