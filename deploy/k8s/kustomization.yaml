# kubectl apply -k deploy/k8s   (set the image: kustomize edit set image speechmesh=REGISTRY/speechmesh:TAG)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: speechmesh
resources:
  - configmap.yaml
  - deployment.yaml
  - services.yaml
  - hpa.yaml
  - pdb.yaml
images:
  - name: speechmesh
    newTag: 0.1.0
