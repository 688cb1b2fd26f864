# kubectl apply -k deploy/k8s   (after creating the Secret rewind-auth, see configmap.yaml)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: rewind
resources:
  - namespace.yaml
  - configmap.yaml
  - redis.yaml
  - inference.yaml
  - admin.yaml
  - safeguard.yaml
images:
  - name: rewind/inference
    newTag: dev
  - name: rewind/services
    newTag: dev
