# kubectl apply -k deploy/k8s   (after creating the token Secret, see docs/DEPLOY.md)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: dexopt
resources:
  - namespace.yaml
  - secret.yaml
  - coordinator.yaml
  - workers.yaml
images:
  - name: dexopt
    newName: registry.example.org/dexopt
    newTag: "0.1.0"
