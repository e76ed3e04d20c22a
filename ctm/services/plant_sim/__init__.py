"""The simulators, Pinocchio and MuJoCo, as drives of the gateway runtime (services/gateway)."""
