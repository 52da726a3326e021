# The coordinator's address. Headless (no cluster IP): each pod of the indexed Job that names
# this Service as its subdomain gets a DNS record <job>-<index>.<service>, so process 0 is
# defoneos-train-0.defoneos-train. Not-ready pods are published too: the other processes must
# find process 0 while it is still starting, before any readiness could be reported.
apiVersion: v1
kind: Service
metadata:
  name: defoneos-train
  labels:
    app.kubernetes.io/name: defoneos-train
spec:
  clusterIP: None
  publishNotReadyAddresses: true
  selector:
    app.kubernetes.io/name: defoneos-train
  ports:
    - name: coordinator
      port: 1234
      targetPort: 1234
      protocol: TCP
