"""Character estimators behind one interface: LSTM / feed-forward IIN, IRC, variational inference."""
