# Headless: DNS answers every ready pod's address, so that clients balance calls over them
# themselves (rndf_client.DistanceClient("dns:///rndf-server.<namespace>.svc.cluster.local:50051")
# round-robins; the server's RNDF_MAX_CONNECTION_AGE_S makes clients re-resolve and rebalance).
apiVersion: v1
kind: Service
metadata:
  name: rndf-server
  labels:
    app.kubernetes.io/name: rndf-server
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: rndf-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
    - name: metrics
      port: 9464
      targetPort: metrics
      protocol: TCP
