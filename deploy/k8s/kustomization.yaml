# kubectl apply -k deploy/k8s   (after `zforce certs --out deploy/k8s/certs --hosts router`)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: zforce
resources:
  - namespace.yaml
  - run-config.yaml
  - router.yaml
  - learner.yaml
  - actors.yaml
# Each role gets the CA and its own certificate and key only, mounted at /certs.
secretGenerator:
  - name: zforce-tls-router
    files: [certs/ca.pem, certs/router.pem, certs/router.key]
  - name: zforce-tls-learner
    files: [certs/ca.pem, certs/learner.pem, certs/learner.key]
  - name: zforce-tls-recorder
    files: [certs/ca.pem, certs/recorder.pem, certs/recorder.key]
  - name: zforce-tls-actor
    files: [certs/ca.pem, certs/actor.pem, certs/actor.key]
images:
  - name: zforce   # set newName/newTag to where the image was pushed, e.g. registry.example/zforce
    newTag: cpu
