# kubectl apply -k deploy/k8s   (after generating the PKI, see README.md):
#   python -m fedvru.server.devcerts deploy/k8s/pki --vehicles 5 --server-name fedvru-server
# Development certificates only; a production fleet brings its own CA, server certificate and
# token hashes into the same Secrets.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: fedvru
labels:
  - pairs:
      app.kubernetes.io/part-of: fedvru
resources:
  - namespace.yaml
  - server.yaml
  - vehicles.yaml
images:
  - name: fedvru
    newTag: dev
secretGenerator:
  - name: fedvru-server-pki
    files:
      - server.pem=pki/server.pem
      - server.key=pki/server.key
      - vehicle-tokens=pki/vehicle-tokens
  - name: fedvru-ca
    files:
      - ca.pem=pki/ca.pem
  - name: fedvru-vehicle-tokens
    files:
      - vehicle-0=pki/vehicles/vehicle-0/token
      - vehicle-1=pki/vehicles/vehicle-1/token
      - vehicle-2=pki/vehicles/vehicle-2/token
      - vehicle-3=pki/vehicles/vehicle-3/token
      - vehicle-4=pki/vehicles/vehicle-4/token
