"""Learned stick/slip classification (seed Ch. 4): data, features, classifiers, the LSTM."""
